"""`Criterion`: total = l1 L_Dflow + l2 L_dep + l3 L_conf over a collated batch (DESIGN §7, contract_train).

Default weights. The paper gives no values for l1..l3 (notes/method.md §7), so they are chosen by the terms'
natural magnitudes: L_conf is unit-free and, for a decent prediction, of order 0.1-1 (Spann3R trains it with
weight 1); L_dep is in the pseudo-label's units, which `stages/video_depth` normalises to median 1 per sequence, so
its MSE is of order 1e-2-1e-1 (weight 1); L_Dflow is in pixels at the training resolution, a few pixels early in
training, so weight 0.1 keeps it of the same order as the others. All are overridable.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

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
    then), since the estimate's fixed principal point (W/2, H/2) makes even the exact pointmaps of an off-centre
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


def _need(batch: dict, key: str) -> torch.Tensor:
    if key not in batch:
        raise ValueError(f"batch lacks '{key}' (needed by the loss); keys present: {sorted(batch)}")
    return batch[key]


class Criterion:
    """Weighted sum of the Endo3R loss terms, each masked per sample by batch['sup'][term] and per pixel.

    Args:
        weights: {"flow": l1, "depth": l2, "conf": l3}; missing keys take `DEFAULT_WEIGHTS`, a weight of 0 or
            None skips the term (not computed, absent from the details).
        **options: fields of `LossOptions`.
    """

    def __init__(self, weights: dict[str, float | None] | None = None, **options) -> None:
        weights = dict(weights or {})
        unknown = sorted(set(weights) - set(TERMS))
        if unknown:
            raise ValueError(f"unknown loss weight(s) {unknown}; valid terms: {list(TERMS)}")
        self.weights = {t: weights.get(t, DEFAULT_WEIGHTS[t]) for t in TERMS}
        for t, w in self.weights.items():
            if w is not None and (not isinstance(w, int | float) or w < 0):
                raise ValueError(f"loss weight '{t}' must be a non-negative number or None, got {w!r}")
        valid = [f.name for f in dataclasses.fields(LossOptions)]
        bad = sorted(set(options) - set(valid))
        if bad:
            raise ValueError(f"unknown loss option(s) {bad}; valid options: {valid}")
        for name in ("flow_camera", "depth_camera"):
            options[name] = _camera_fit(name, options.get(name))
        self.options = LossOptions(**options)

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

    def __call__(self, pred: dict, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """Total loss of a batch.

        Args:
            pred: model output with "pts3d_world" (B, T, H, W, 3) and "conf" (B, T, H, W).
            batch: the collated batch of the training contract (rgb, K, T_wc, depth, depth_valid, flow_fwd,
                flow_valid, depth_pseudo, depth_pseudo_valid, sup{conf, flow, depth, metric}); only the fields of
                the active terms are read.

        Returns:
            loss () and details: "loss", and for each active term "<term>" (unweighted value), "<term>/n" (valid
            pixel count) and term-specific diagnostics "<term>/<name>".
        """
        if "pts3d_world" not in pred or "conf" not in pred:
            raise ValueError(f"pred must hold 'pts3d_world' and 'conf', got keys {sorted(pred)}")
        pts, conf = pred["pts3d_world"], pred["conf"]
        if pts.ndim != 5:
            raise ValueError(f"pred['pts3d_world'] must have shape (B, T, H, W, 3), got {tuple(pts.shape)}")
        B = pts.shape[0]
        sup = _need(batch, "sup")
        o = self.options
        total = graph_zero(pts, conf)
        details: dict[str, float] = {}
        K = batch.get("K") if o.calibrated_K else None
        K = None if K is None else K.to(pts.device)
        for term in self.active_terms():
            m = sample_mask(sup.get(term), B, pts.device, f"batch['sup']['{term}']")
            if term == "conf":
                gt, valid = gt_pointmaps(
                    _need(batch, "depth").to(pts.device),
                    _need(batch, "depth_valid").to(pts.device),
                    _need(batch, "K").to(pts.device),
                    _need(batch, "T_wc").to(pts.device),
                )
                metric = sup.get("metric")
                metric = None if metric is None else sample_mask(metric, B, pts.device, "batch['sup']['metric']")
                value, d = conf_loss(pts, conf, gt, valid, m, alpha=o.alpha, metric=metric, metric_scale=o.metric_scale)
            elif term == "flow":
                value, d = flow_loss(
                    pts,
                    _need(batch, "flow_fwd").to(pts.device),
                    _need(batch, "flow_valid").to(pts.device),
                    m,
                    camera=o.flow_camera,
                    K=K,
                )
            else:
                value, d = depth_loss(
                    pts,
                    _need(batch, "depth_pseudo").to(pts.device),
                    _need(batch, "depth_pseudo_valid").to(pts.device),
                    m,
                    grad_weight=o.depth_grad_weight,
                    scales=o.depth_scales,
                    camera=o.depth_camera,
                    K=K,
                )
            total = total + float(self.weights[term]) * value
            details.update(d)
        details["loss"] = float(total.detach())
        return total, details
