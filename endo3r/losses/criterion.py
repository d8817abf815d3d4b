"""`Criterion`: total = l1 L_Dflow + l2 L_dep + l3 L_conf over a collated batch (Endo3R paper §2.4).

Default weights. The paper names l1..l3 (§2.4) but gives no values, so they are chosen by the terms'
natural magnitudes: L_conf is unit-free and, for a decent prediction, of order 0.1-1 (Spann3R trains it with
weight 1); L_dep is in the pseudo-label's units, which `stages/video_depth` normalises to median 1 per sequence, so
its MSE is of order 1e-2-1e-1 (weight 1); L_Dflow is in pixels at the training resolution, a few pixels early in
training, so weight 0.1 keeps it of the same order as the others. All are overridable.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from contextlib import nullcontext
from dataclasses import dataclass, field

import torch

from endo3r.geometry.camera import check_principal_point
from endo3r.losses.camera_fit import CameraFit
from endo3r.losses.masking import graph_zero, sample_mask
from endo3r.losses.terms import conf_loss, depth_loss, flow_loss, gt_pointmaps

logger = logging.getLogger(__name__)

__all__ = ["DEFAULT_WEIGHTS", "TERMS", "Criterion", "LossOptions"]

TERMS = ("flow", "depth", "conf")
DEFAULT_WEIGHTS: dict[str, float] = {"flow": 0.1, "depth": 1.0, "conf": 1.0}


@dataclass
class LossOptions:
    """Options of the loss terms (keyword arguments of `Criterion`)."""

    alpha: float = 0.2
    """L_conf weight of -log(conf) (DUSt3R 0.2; Spann3R anneals 0.4 -> 0.2, a trainer may set `criterion.alpha`)."""
    metric_scale: bool = False
    """L_conf: for samples with sup.metric, normalise the prediction by the GT factor (supervise scale)."""
    calibrated_K: bool = True
    """L_Dflow and L_dep: use batch['K'] where it is a valid calibration (all-zero K = none: the pointmap estimate
    then), since the estimate's fixed principal point (`Criterion`'s `principal_point`) makes even the exact
    pointmaps of an off-centre
    camera cost (0.64 px of L_Dflow at GT against 0.045 px with the calibration, tests/losses/test_losses_learn.py),
    so L_Dflow would pull against L_conf's GT geometry."""
    flow_camera: CameraFit = field(default_factory=CameraFit)
    """L_Dflow: how each frame's camera is fitted (`loss.options.flow_camera.iters=...`)."""
    depth_grad_weight: float = 1.0
    """L_dep: weight of the gradient-matching term."""
    depth_scales: int = 4
    """L_dep: number of gradient-matching scales."""
    depth_camera: CameraFit = field(default_factory=CameraFit)
    """L_dep: how each frame's camera (t > 0) is fitted."""
    conf_both_branches: bool = True
    """L_conf: also supervise the target branch's prediction of frames 1..T-2 (pred['steps'][k].pts3d_next), as
    Spann3R (and DUSt3R, both views) do; false = only the one prediction per frame in pred['pts3d_world']."""


def _camera_fit(name: str, value) -> CameraFit:
    """A `CameraFit` from a config mapping (`loss.options.flow_camera.iters=6`), checking its keys."""
    if value is None or isinstance(value, CameraFit):
        return value if value is not None else CameraFit()
    if not isinstance(value, Mapping):
        raise ValueError(f"loss option {name!r}: expected a mapping of CameraFit fields, got {value!r}")
    valid = [f.name for f in dataclasses.fields(CameraFit)]
    bad = sorted(set(value) - set(valid))
    if bad:
        raise ValueError(f"unknown key(s) {bad} in loss option {name!r}; valid keys: {valid}")
    return CameraFit(**value)


def _full(x: torch.Tensor) -> torch.Tensor:
    """`x` in fp32 when it is a half type (fp16 / bf16), else unchanged (fp64 tests stay fp64)."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _target_branch(pred: dict, T: int) -> tuple[torch.Tensor | None, torch.Tensor | None, list[int] | None]:
    """The target branch's predictions of frames 1..T-2 from pred['steps'] (the last frame's is already in
    pred['pts3d_world']): (B, E, H, W, 3) points, (B, E, H, W) confidences (fp32) and their E frame indices, or
    Nones when the prediction has no steps or no such frame (T = 2)."""
    steps = [s for s in pred.get("steps") or [] if s.index + 1 < T - 1]
    if not steps:
        return None, None, None
    pts = torch.stack([_full(s.pts3d_next) for s in steps], 1)
    conf = torch.stack([_full(s.conf_next) for s in steps], 1)
    return pts, conf, [s.index + 1 for s in steps]


def _check_calibrated(K: torch.Tensor, sup: torch.Tensor, batch: dict) -> None:
    """L_conf unprojects GT depth with batch['K']: a supervised clip without a calibration (the contract's all-zero
    K) would turn into NaN pointmaps and a bare non-finite loss, so name the clips instead."""
    if K.ndim != 3 or K.shape[-2:] != (3, 3):
        raise ValueError(f"batch['K'] must have shape (B, 3, 3), got {tuple(K.shape)}")
    ok = torch.isfinite(K).flatten(1).all(1) & (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0)
    # one transfer of B flags (nonzero + tolist would wait for the device twice)
    bad = [b for b, flag in enumerate((sup & ~ok).tolist()) if flag]
    if bad:
        meta = batch.get("meta") or [{}] * K.shape[0]
        clips = [(meta[b].get("dataset"), meta[b].get("sequence"), (meta[b].get("frames") or [None])[0]) for b in bad]
        raise ValueError(
            f"batch['sup']['conf'] is set for clips {clips} (dataset, sequence, first frame) whose batch['K'] is not "
            "a calibration (k.npy missing or zero focal); L_conf needs K to unproject the GT depth"
        )


def _need(batch: dict, key: str) -> torch.Tensor:
    if key not in batch:
        raise ValueError(f"batch lacks '{key}' (needed by the loss); keys present: {sorted(batch)}")
    return batch[key]


class Criterion:
    """Weighted sum of the Endo3R loss terms, each masked per sample by batch['sup'][term] and per pixel.

    Args:
        weights: {"flow": l1, "depth": l2, "conf": l3}; missing keys take `DEFAULT_WEIGHTS`, a weight of 0 or
            None skips the term (not computed, absent from the details).
        principal_point: the convention of the cameras L_Dflow and L_dep estimate from the pointmap, the trained
            network's `ModelConfig.principal_point`, so that inference recovers K as training did. Required, with no
            default: a default here would be a second source beside the network's config, silently training a
            "half_size" network's losses about another centre (training passes it through `build_criterion`).
        **options: fields of `LossOptions`.
    """

    def __init__(self, weights: dict[str, float | None] | None = None, *, principal_point: str, **options) -> None:
        weights = dict(weights or {})
        unknown = sorted(set(weights) - set(TERMS))
        if unknown:
            raise ValueError(
                f"unknown loss weight(s) {unknown} (config key loss.weights); valid terms: {list(TERMS)}; a new term "
                "is added to TERMS, DEFAULT_WEIGHTS and a branch of Criterion._total in endo3r/losses/criterion.py "
                "(see the module docstring of endo3r/losses/terms.py)"
            )
        self.weights = {t: weights.get(t, DEFAULT_WEIGHTS[t]) for t in TERMS}
        for t, w in self.weights.items():
            if w is not None and (not isinstance(w, int | float) or w < 0):
                raise ValueError(f"loss weight loss.weights.{t} must be a non-negative number or null, got {w!r}")
        valid = [f.name for f in dataclasses.fields(LossOptions)]
        bad = sorted(set(options) - set(valid))
        if bad:
            raise ValueError(f"unknown loss option(s) {bad} (config key loss.options); valid options: {valid}")
        for name in ("flow_camera", "depth_camera"):
            options[name] = _camera_fit(name, options.get(name))
        self.options = LossOptions(**options)
        # an unknown name fails here, not at the first training step
        self.principal_point = check_principal_point(principal_point, "principal_point")

    @property
    def alpha(self) -> float:
        """L_conf's alpha (settable, for a curriculum)."""
        return self.options.alpha

    @alpha.setter
    def alpha(self, value: float) -> None:
        self.options.alpha = float(value)

    def active_terms(self) -> list[str]:
        """Terms with a positive weight, in evaluation order."""
        return [t for t in TERMS if self.weights[t]]

    def __call__(self, pred: dict, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Total loss of a batch.

        Args:
            pred: model output with "pts3d_world" (B, T, H, W, 3) and "conf" (B, T, H, W), and optionally "steps"
                (the `StepOutput`s, whose target-branch predictions L_conf also supervises, `conf_both_branches`).
            batch: the collated batch of the training contract (rgb, K, T_wc, depth, depth_valid, flow_fwd,
                flow_valid, depth_pseudo, depth_pseudo_valid, sup{conf, flow, depth, metric}); only the fields of
                the active terms are read.

        Returns:
            loss () and details: "loss", and for each active term "<term>" (unweighted value), "<term>/n" (valid
            pixel count, int64) and term-specific diagnostics "<term>/<name>". Every detail is a detached () tensor
            on the loss's device, never a Python number: reading one is a host synchronisation (a stream wait on
            CUDA), left to whoever needs the number (`float(details["conf"])`); a logger takes them as they are.
        """
        if "pts3d_world" not in pred or "conf" not in pred:
            raise ValueError(f"pred must hold 'pts3d_world' and 'conf', got keys {sorted(pred)}")
        pts, conf = pred["pts3d_world"], pred["conf"]
        if pts.ndim != 5:
            raise ValueError(f"pred['pts3d_world'] must have shape (B, T, H, W, 3), got {tuple(pts.shape)}")
        # Lightning's bf16/16-mixed runs the training step under autocast, which would run the terms' einsums
        # (Gauss-Newton camera fits, projections) in half precision: measured on an exact ray-cast clip at 320x256,
        # L_Dflow of the exact pointmaps is 0.37 px under bf16 autocast against 6e-5 px in fp32. The losses are cheap
        # next to the network, so they always run in full precision.
        dev = pts.device.type
        # a device type without autocast (meta, used by the device-placement tests) cannot even disable it
        no_amp = (
            torch.autocast(device_type=dev, enabled=False) if torch.amp.is_autocast_available(dev) else nullcontext()
        )
        with no_amp:
            return self._total(_full(pts), _full(conf), _target_branch(pred, pts.shape[1]), batch)

    def _total(self, pts: torch.Tensor, conf: torch.Tensor, extra: tuple, batch: dict) -> tuple[torch.Tensor, dict]:
        """`__call__` on fp32 predictions with autocast off; `extra` from `_target_branch`."""
        B = pts.shape[0]
        sup = _need(batch, "sup")
        o = self.options
        total = graph_zero(pts, conf)
        details: dict[str, torch.Tensor] = {}
        K = batch.get("K") if o.calibrated_K else None
        K = None if K is None else K.to(pts.device)
        for term in self.active_terms():
            m = sample_mask(sup.get(term), B, pts.device, f"batch['sup']['{term}']")
            if term == "conf":
                K_conf = _need(batch, "K").to(pts.device)
                _check_calibrated(K_conf, m, batch)
                gt, valid = gt_pointmaps(
                    _need(batch, "depth").to(pts.device),
                    _need(batch, "depth_valid").to(pts.device),
                    K_conf,
                    _need(batch, "T_wc").to(pts.device),
                )
                metric = sup.get("metric")
                metric = None if metric is None else sample_mask(metric, B, pts.device, "batch['sup']['metric']")
                extra_pts, extra_conf, frames = extra if o.conf_both_branches else (None, None, None)
                value, d = conf_loss(
                    pts,
                    conf,
                    gt,
                    valid,
                    m,
                    alpha=o.alpha,
                    metric=metric,
                    metric_scale=o.metric_scale,
                    extra_pts=extra_pts,
                    extra_conf=extra_conf,
                    extra_frames=frames,
                )
            elif term == "flow":
                value, d = flow_loss(
                    pts,
                    _need(batch, "flow_fwd").to(pts.device),
                    _need(batch, "flow_valid").to(pts.device),
                    m,
                    camera=o.flow_camera,
                    K=K,
                    principal_point=self.principal_point,
                )
            elif term == "depth":
                value, d = depth_loss(
                    pts,
                    _need(batch, "depth_pseudo").to(pts.device),
                    _need(batch, "depth_pseudo_valid").to(pts.device),
                    m,
                    grad_weight=o.depth_grad_weight,
                    scales=o.depth_scales,
                    camera=o.depth_camera,
                    K=K,
                    principal_point=self.principal_point,
                )
            else:  # a name added to TERMS without a branch must not fall through to another term's loss
                raise ValueError(
                    f"loss term {term!r} is in TERMS but Criterion._total has no branch for it: add "
                    f'`elif term == "{term}":` calling its function in endo3r/losses/criterion.py'
                )
            total = total + float(self.weights[term]) * value
            details.update(d)
        details["loss"] = total.detach()
        return total, details
