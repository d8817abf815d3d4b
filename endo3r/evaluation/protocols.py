"""Depth evaluation protocols of the released Endo3R code, EndoDAC and the video-depth benchmarks.

A protocol is a pure function of one sequence's (pred, gt) depth maps: it aligns the prediction's scale (per
sequence or per frame), applies the depth caps, and computes the standard metrics per frame. Sequences are then
combined frame-weighted (every evaluated frame counts once), as the released Endo3R evaluation does.

- `released`: Endo3R's released `eval/depth_evaluation.py`. Both maps resized (nearest) to 320x256, valid pixels
  min < gt < max, ONE median ratio over all valid pixels of the sequence, prediction clamped to [min, max].
  The released code divides the SCARED uint16 PNGs by 1000, i.e. it works in metres if the PNGs hold mm, so its
  caps [1e-4, 100] are metres here by default (`cap_unit_mm=1000`: 0.1 mm .. 100 m, the upper cap is inactive).
  Whether the PNGs really hold mm is unverified (inferred: the paper's SCARED RMSE of 1.209 fits mm, not metres);
  `cap_unit_mm=1` reads the caps as mm.
- `per_frame_median`: EndoDAC / AF-SfMLearner / Monodepth2 (`EndoDAC:evaluate_depth.py`), scored at the GT's own
  resolution (`score_at="gt"`): the GT is not resized; the predicted depth becomes disparity, is resized
  bilinearly (`cv2.resize`, INTER_LINEAR) to the GT's size and inverted back to depth; valid GT
  lo < gt < hi; one median ratio per frame over the valid pixels; prediction clamped to [lo, hi]; metrics per
  frame, averaged. Caps 1e-3 .. 150 mm (100 mm on C3VD). EndoDAC's per-dataset crops of the raw frames (Hamlyn
  sequences > 13, C3VD) are applied before the prediction (`input_crop="endodac"`, `endo3r.evaluation.crops`).
  A predictor that centre-cropped its input to its own aspect (the Reconstructor does; EndoDAC's loader stretches
  instead) covers only the matching centre window of the GT: its disparity is resized into that window and the
  GT outside it is not scored, which `coverage` reports.
- `scale_shift_disparity`: video-depth papers (DepthCrafter / Video Depth Anything benchmark): one least-squares
  scale and shift of the predicted disparity to the GT disparity over the whole sequence, back to depth, clamped.
  The benchmark stacks only the first `max_eval_len` frames (110, or 500) of each video: `max_frames=110` gives
  that; by default every frame is fitted and scored.

Which pixels count: the GT alone defines them (min < gt < max, finite), as in every reference protocol, so a
prediction cannot choose where it is scored. A non-finite predicted pixel (NaN outside the Reconstructor's field of
view, or a failed frame) has no depth to align or score: it is left out of both, and counted, so each result says
how many GT frames and pixels went unscored (`gt_frames`, `coverage`) instead of hiding them.

Uncertainty: beside every average over frames (one sequence's, and the frame-weighted one over sequences, which is
the mean over all their frames) the results carry the Student-t interval of that mean over its frames, as EndoDAC
prints it (`scipy.stats.t.interval(0.95, n-1, loc=mean, scale=sem)`; `endo3r.evaluation.metrics.metric_intervals`).
Frames of one video are correlated, so it describes the spread of the per-frame numbers rather than a confidence
interval over independent samples; it is the protocol's number, reported for fidelity.

Depth maps are millimetres; RMSE and SqRel come out in mm.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from endo3r.evaluation.crops import CROP_SETS
from endo3r.evaluation.metrics import CI_LEVEL, DEPTH_METRICS, depth_metrics, metric_intervals
from endo3r.geometry.align import fit_scale_shift

logger = logging.getLogger(__name__)

__all__ = [
    "DepthProtocol",
    "SequenceDepthResult",
    "PROTOCOLS",
    "DATASET_MAX_DEPTH_MM",
    "get_protocol",
    "resolve_protocols",
    "evaluate_sequence",
    "evaluate_depth",
    "combine_sequences",
    "FrameAccumulator",
    "gt_window",
    "prediction_at_gt",
    "check_fit",
]

ALIGNMENTS = ("sequence_median", "frame_median", "sequence_scale_shift_disparity", "none")
SCORE_AT = ("prediction", "gt")
PER_FRAME_ALIGNMENTS = ("frame_median", "none")
PREDICTION_FITS = ("centre_crop", "resize")
"""How a predictor mapped its input frame to its output grid: crop the centre to its aspect then resize
(`endo3r.backends.rectify.crop_resize`, the Reconstructor), or resize the whole frame (EndoDAC's loader)."""


def check_fit(fit: str, what: str) -> None:
    """Refuse a fit outside `PREDICTION_FITS` with a ValueError naming `what` gave it (e.g. the predictor's
    input_fit): an unknown fit would otherwise score the GT against the wrong window of the frame."""
    if fit not in PREDICTION_FITS:
        raise ValueError(f"{what}: expected one of {PREDICTION_FITS}, got {fit!r}")


@dataclass(frozen=True)
class DepthProtocol:
    """How predictions are aligned, capped and resized before the depth metrics."""

    name: str
    """Protocol id (a key of `PROTOCOLS` for the built-in ones)."""
    alignment: str
    """One of: sequence_median, frame_median, sequence_scale_shift_disparity, none."""
    min_depth: float
    """Lower cap (> 0) in units of `cap_unit_mm`: valid GT is strictly above it; predictions are clamped up to it."""
    max_depth: float
    """Upper cap in units of `cap_unit_mm`: valid GT is strictly below it; predictions are clamped down to it."""
    cap_unit_mm: float = 1.0
    """Millimetres per cap unit (1000: the caps are metres)."""
    size_hw: tuple[int, int] | None = None
    """Resize both maps (nearest, no crop) to this (H, W) before anything else; None keeps the given size."""
    disp_floor: float = 1e-3
    """scale_shift_disparity only: floor of the aligned disparity (1/mm), as the benchmark clips it."""
    score_at: str = "prediction"
    """Grid the metrics are computed on: 'prediction' (GT brought to the prediction's size) or 'gt' (the GT's own)."""
    input_crop: str = "none"
    """Crop set applied to the raw frames before prediction (`endo3r.evaluation.crops.CROP_SETS`)."""

    def __post_init__(self) -> None:
        if self.alignment not in ALIGNMENTS:
            raise ValueError(f"DepthProtocol.alignment: expected one of {ALIGNMENTS}, got {self.alignment!r}")
        # min_depth > 0: a prediction <= 0 is clamped up to it and scored; a zero cap would drop it from the metrics
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(
                f"DepthProtocol {self.name}: need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}"
            )
        if not self.cap_unit_mm > 0:
            raise ValueError(f"DepthProtocol.cap_unit_mm: expected > 0, got {self.cap_unit_mm}")
        if self.score_at not in SCORE_AT:
            raise ValueError(f"DepthProtocol.score_at: expected one of {SCORE_AT}, got {self.score_at!r}")
        # scoring at the GT's resolution streams frame by frame; a sequence-wide alignment would need every
        # full-resolution GT frame of the sequence in memory at once
        if self.score_at == "gt" and self.alignment not in PER_FRAME_ALIGNMENTS:
            raise ValueError(
                f"DepthProtocol {self.name}: score_at='gt' needs a per-frame alignment {PER_FRAME_ALIGNMENTS}, "
                f"got alignment={self.alignment!r}"
            )
        if self.score_at == "gt" and self.size_hw is not None:
            raise ValueError(f"DepthProtocol {self.name}: score_at='gt' keeps the GT's size; size_hw must be None")
        if self.input_crop not in CROP_SETS:
            raise ValueError(f"DepthProtocol.input_crop: expected one of {CROP_SETS}, got {self.input_crop!r}")

    @property
    def caps_mm(self) -> tuple[float, float]:
        """(min, max) caps in millimetres."""
        return self.min_depth * self.cap_unit_mm, self.max_depth * self.cap_unit_mm


PROTOCOLS: dict[str, DepthProtocol] = {
    "released": DepthProtocol("released", "sequence_median", 1e-4, 100.0, cap_unit_mm=1000.0, size_hw=(256, 320)),
    "per_frame_median": DepthProtocol(
        "per_frame_median", "frame_median", 1e-3, 150.0, score_at="gt", input_crop="endodac"
    ),
    "scale_shift_disparity": DepthProtocol("scale_shift_disparity", "sequence_scale_shift_disparity", 1e-3, 150.0),
}
"""Built-in protocols by name."""

DATASET_MAX_DEPTH_MM: dict[str, float] = {"c3vd": 100.0}
"""Upper depth cap (mm) of the mm-capped protocols where a dataset differs from 150 mm (EndoDAC: C3VD 100), keyed by
ADAPTER id (`Sequence.dataset` of the adapter's frames, a dataset yaml's `source.adapter`), as the input crops of
`endo3r.evaluation.crops` are: the cap belongs to the data's encoding (C3VD's GT saturates at 100 mm), so every
dataset config reading it (`c3vd`, a `c3vd_test` split, ...) gets it."""


def get_protocol(name: str, dataset: str | None = None, overrides: Mapping | None = None) -> DepthProtocol:
    """A built-in protocol, with the dataset's cap and any field overrides applied.

    Args:
        name: a key of `PROTOCOLS`.
        dataset: adapter id of the frames (`Sequence.dataset` of an adapter's sequence, `source.adapter` of a dataset
            yaml; not the yaml's own name); sets `max_depth` from `DATASET_MAX_DEPTH_MM` for the mm-capped protocols.
        overrides: DepthProtocol fields to replace (e.g. {'cap_unit_mm': 1.0}).

    Raises:
        ValueError: unknown protocol name or field.
    """
    if name not in PROTOCOLS:
        raise ValueError(f"unknown depth protocol {name!r}; expected one of {sorted(PROTOCOLS)}")
    proto = PROTOCOLS[name]
    if dataset in DATASET_MAX_DEPTH_MM and proto.cap_unit_mm == 1.0:
        proto = dataclasses.replace(proto, max_depth=DATASET_MAX_DEPTH_MM[dataset])
    overrides = dict(overrides or {})
    valid = {f.name for f in dataclasses.fields(DepthProtocol)} - {"name", "alignment"}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"depth protocol {name!r}: unknown field(s) {unknown}; valid: {sorted(valid)}")
    if "size_hw" in overrides and overrides["size_hw"] is not None:
        overrides["size_hw"] = tuple(int(v) for v in overrides["size_hw"])
    return dataclasses.replace(proto, **overrides)


def resolve_protocols(
    protocols: str | Sequence[str], overrides: Mapping | None = None, dataset: str | None = None
) -> list[str]:
    """The protocol names `protocols` stands for ('all': every built-in one, sorted), each built once with
    `overrides` so that a misspelt name or field fails before any prediction rather than at the first sequence.

    Args:
        protocols: 'all', one name of `PROTOCOLS`, or a list of them.
        overrides: DepthProtocol field overrides applied to every protocol (`protocol_params`).
        dataset: adapter id whose depth caps apply (see `get_protocol`); None: the default caps.

    Raises:
        ValueError: an unknown name; an unknown field, or a value DepthProtocol refuses, naming `protocol_params`.
    """
    names = sorted(PROTOCOLS) if protocols == "all" else [protocols] if isinstance(protocols, str) else list(protocols)
    for name in names:
        if name not in PROTOCOLS:
            raise ValueError(f"protocol={name!r}: unknown depth protocol; expected all or one of {sorted(PROTOCOLS)}")
        try:
            get_protocol(name, dataset, overrides)
        except (TypeError, ValueError) as err:  # TypeError: a value of the wrong type meets a comparison
            raise ValueError(f"protocol_params={dict(overrides or {})}: {err}") from err
    return names


@dataclass
class SequenceDepthResult:
    """Depth metrics of one sequence under one protocol."""

    frames: int
    """Frames with at least one scored pixel (valid GT and a finite prediction): the weight when combining."""
    metrics: dict[str, float]
    """Per-frame metrics averaged over those frames (NaN when there are none)."""
    gt_frames: int = 0
    """Frames with at least one valid GT pixel; more than `frames` when a prediction gave no depth on some."""
    gt_pixels: int = 0
    """Valid GT pixels over the sequence."""
    scored_pixels: int = 0
    """Valid GT pixels that also have a finite prediction (the ones aligned and scored)."""
    per_frame: list[dict[str, float]] = field(default_factory=list)
    """Metrics of every evaluated frame, in order."""
    scales: list[float] = field(default_factory=list)
    """The alignment scale(s): one for per-sequence alignments, one per frame otherwise."""
    shift: float | None = None
    """Disparity shift of the scale+shift alignment (1/mm)."""

    @property
    def coverage(self) -> float:
        """scored_pixels / gt_pixels (NaN without valid GT)."""
        return self.scored_pixels / self.gt_pixels if self.gt_pixels else float("nan")

    def intervals(self, level: float = CI_LEVEL) -> dict:
        """Student-t intervals of `metrics` over the sequence's frames (`metrics.metric_intervals`; n = frames)."""
        return _intervals(self.per_frame, self.metrics, level)


def _intervals(per_frame: list[dict[str, float]], means: Mapping[str, float], level: float) -> dict:
    record = metric_intervals(per_frame, DEPTH_METRICS, means, level)
    if record["reason"] and len(per_frame) >= 2:
        logger.warning("depth t-intervals: %s", record["reason"])
    return record


def _prepare(
    preds: Sequence[np.ndarray], gts: Sequence[np.ndarray], proto: DepthProtocol
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """float64 maps at the protocol size, with the GT validity masks (GT only: see the module docstring)."""
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} predicted depth maps but {len(gts)} ground-truth maps")
    lo, hi = proto.caps_mm
    out_p, out_g, masks = [], [], []
    for k, (p, g) in enumerate(zip(preds, gts)):
        p = np.asarray(p, dtype=np.float64)
        g = np.asarray(g, dtype=np.float64)
        if proto.size_hw is not None:
            h, w = proto.size_hw
            p = cv2.resize(p, (w, h), interpolation=cv2.INTER_NEAREST) if p.shape != (h, w) else p
            g = cv2.resize(g, (w, h), interpolation=cv2.INTER_NEAREST) if g.shape != (h, w) else g
        if p.shape != g.shape or p.ndim != 2:
            raise ValueError(f"frame {k}: prediction {p.shape} and ground truth {g.shape} must be equal (H, W) maps")
        out_p.append(p)
        out_g.append(g)
        masks.append((g > lo) & (g < hi) & np.isfinite(g))
    return out_p, out_g, masks


def _median_ratio(pred: np.ndarray, gt: np.ndarray) -> float:
    """median(gt) / median(pred) over the same pixels, all of them as the reference protocols do (a prediction
    <= 0 still counts: the clamp later sends it to the lower cap); NaN when median(pred) <= 0 or no pixel."""
    if pred.size == 0:
        return float("nan")
    med = float(np.median(pred))
    return float(np.median(gt)) / med if med > 0 else float("nan")


def _frame_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, lo: float, hi: float) -> dict[str, float]:
    return depth_metrics(np.clip(pred, lo, hi), gt, mask)


def _log_unscored(proto: DepthProtocol, unscored: list[int], scored_pixels: int, gt_pixels: int) -> None:
    if unscored:
        logger.warning(
            "depth protocol %s: %d frame(s) with ground truth have no finite predicted depth and are not scored: %s",
            proto.name,
            len(unscored),
            unscored[:20],
        )
    if scored_pixels < gt_pixels:
        logger.info(
            "depth protocol %s: %d of %d valid GT pixels have a finite prediction", proto.name, scored_pixels, gt_pixels
        )


def gt_window(gt_hw: tuple[int, int], pred_hw: tuple[int, int], fit: str = "centre_crop") -> tuple[int, int, int, int]:
    """The part of the GT grid a prediction covers, as (y0, y1, x0, x1) (end exclusive).

    Args:
        gt_hw: (H, W) of the GT (the grid of the frame the predictor was given).
        pred_hw: (h, w) of the prediction.
        fit: one of `PREDICTION_FITS`; 'centre_crop' reproduces `crop_resize`'s centre crop (same rounding), so
            the window holds exactly the pixels the predictor saw; 'resize' covers the whole GT.

    Raises:
        ValueError: unknown fit.
    """
    check_fit(fit, "gt_window: fit")
    h, w = gt_hw
    th, tw = pred_hw
    if fit == "resize" or h * tw == w * th:
        return 0, h, 0, w
    if h * tw > w * th:  # taller than the prediction's aspect: rows were cut
        ch = round(w * th / tw)
        y0 = (h - ch) // 2
        return y0, y0 + ch, 0, w
    cw = round(h * tw / th)
    x0 = (w - cw) // 2
    return 0, h, x0, x0 + cw


def prediction_at_gt(pred: np.ndarray, gt_hw: tuple[int, int], window: tuple[int, int, int, int]) -> np.ndarray:
    """A predicted depth map moved onto the GT grid the way EndoDAC does it: in disparity, bilinearly.

    Depth -> disparity 1/depth -> `cv2.resize` (INTER_LINEAR, cv2's half-pixel-centre convention) to the window's
    size -> depth 1/disparity. A prediction already of the window's size is used as it is (the round trip would
    be an identity). A depth of 0 is an infinite disparity; NaN (no prediction) spreads to the GT pixels whose
    bilinear footprint touches it, which then go unscored.

    Args:
        pred: (h, w) predicted depth (any scale).
        gt_hw: (H, W) of the GT.
        window: (y0, y1, x0, x1) of the GT the prediction covers (`gt_window`).

    Returns:
        (H, W) float64 depth; NaN outside the window.
    """
    y0, y1, x0, x1 = window
    p = np.asarray(pred, dtype=np.float64)
    if p.shape != (y1 - y0, x1 - x0):
        with np.errstate(divide="ignore"):
            disp = cv2.resize(1.0 / p, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
            p = 1.0 / disp
    out = np.full(gt_hw, np.nan)
    out[y0:y1, x0:x1] = p
    return out


class FrameAccumulator:
    """A per-frame protocol scored one frame at a time at the GT's resolution (`score_at='gt'`).

    Holds only per-frame numbers, so a caller can drop each full-resolution GT frame as soon as it is added.
    """

    def __init__(self, protocol: DepthProtocol | str, fit: str = "centre_crop"):
        """
        Args:
            protocol: a protocol with score_at='gt' (a `DepthProtocol` or a built-in name).
            fit: how the predictor mapped its input to its output (`PREDICTION_FITS`).

        Raises:
            ValueError: a protocol scored at the prediction's size, or an unknown fit.
        """
        self.proto = get_protocol(protocol) if isinstance(protocol, str) else protocol
        if self.proto.score_at != "gt":
            raise ValueError(f"FrameAccumulator: protocol {self.proto.name} has score_at={self.proto.score_at!r}")
        check_fit(fit, f"FrameAccumulator({self.proto.name}): fit")
        self.fit = fit
        self._added = 0
        self._gt_frames = self._gt_pixels = self._scored_pixels = 0
        self._unscored: list[int] = []
        self._per_frame: list[dict[str, float]] = []
        self._scales: list[float] = []

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """Score one frame.

        Args:
            pred: (h, w) predicted depth (any scale), NaN where there is none.
            gt: (H, W) GT depth in mm at its own resolution, <= 0 where unknown.
        """
        k = self._added
        self._added += 1
        gt = np.asarray(gt, dtype=np.float64)
        pred = np.asarray(pred)
        if gt.ndim != 2 or pred.ndim != 2:
            raise ValueError(f"frame {k}: prediction {pred.shape} and ground truth {gt.shape} must be (H, W) maps")
        lo, hi = self.proto.caps_mm
        p = prediction_at_gt(pred, gt.shape, gt_window(gt.shape, pred.shape, self.fit))
        gt_mask = (gt > lo) & (gt < hi) & np.isfinite(gt)
        mask = gt_mask & np.isfinite(p)
        n_gt, n_scored = int(gt_mask.sum()), int(mask.sum())
        self._gt_pixels += n_gt
        self._scored_pixels += n_scored
        self._gt_frames += bool(n_gt)
        if not n_scored:
            if n_gt:
                self._unscored.append(k)
            return
        if self.proto.alignment == "frame_median":
            s = _median_ratio(p[mask], gt[mask])
            self._scales.append(s)
            p = p * s
        self._per_frame.append(_frame_metrics(p, gt, mask, lo, hi))

    def result(self) -> SequenceDepthResult:
        """The sequence's result over the frames added so far (same fields as `evaluate_sequence`)."""
        _log_unscored(self.proto, self._unscored, self._scored_pixels, self._gt_pixels)
        counts = {"gt_frames": self._gt_frames, "gt_pixels": self._gt_pixels, "scored_pixels": self._scored_pixels}
        if not self._per_frame:
            logger.warning(
                "depth protocol %s: no frame has a valid ground-truth pixel with a prediction", self.proto.name
            )
            return SequenceDepthResult(frames=0, metrics=dict.fromkeys(DEPTH_METRICS, float("nan")), **counts)
        if not all(np.isfinite(self._scales)):
            logger.warning(
                "depth protocol %s: alignment undefined (median prediction <= 0); frames score NaN", self.proto.name
            )
        metrics = {n: float(np.mean([m[n] for m in self._per_frame])) for n in DEPTH_METRICS}
        return SequenceDepthResult(
            frames=len(self._per_frame),
            metrics=metrics,
            per_frame=list(self._per_frame),
            scales=list(self._scales),
            **counts,
        )


def evaluate_sequence(
    preds: Sequence[np.ndarray],
    gts: Sequence[np.ndarray],
    protocol: DepthProtocol | str,
    fit: str = "centre_crop",
) -> SequenceDepthResult:
    """Depth metrics of one sequence.

    Args:
        preds: T predicted depth maps (H, W), mm (any scale for the aligned protocols).
        gts: T ground-truth depth maps (H, W), mm, <= 0 where unknown; same size as the predictions unless the
            protocol resizes both or scores at the GT's resolution (score_at='gt': any size).
        protocol: a `DepthProtocol` or a built-in name.
        fit: score_at='gt' only: how the predictor mapped its input frame (the GT's grid) to its output
            (`PREDICTION_FITS`; 'centre_crop' scores only the GT window the prediction saw).

    Returns:
        The sequence's result; frames with no valid GT pixel are left out (and do not count in `frames`).
    """
    proto = get_protocol(protocol) if isinstance(protocol, str) else protocol
    if proto.score_at == "gt":
        if len(preds) != len(gts):
            raise ValueError(f"{len(preds)} predicted depth maps but {len(gts)} ground-truth maps")
        acc = FrameAccumulator(proto, fit)
        for p, g in zip(preds, gts):
            acc.add(p, g)
        return acc.result()
    lo, hi = proto.caps_mm
    preds, gts, gt_masks = _prepare(preds, gts, proto)
    masks = [m & np.isfinite(p) for m, p in zip(gt_masks, preds)]
    keep = [k for k, m in enumerate(masks) if m.any()]
    counts = {
        "gt_frames": sum(bool(m.any()) for m in gt_masks),
        "gt_pixels": int(sum(m.sum() for m in gt_masks)),
        "scored_pixels": int(sum(m.sum() for m in masks)),
    }
    unscored = [k for k, (g, m) in enumerate(zip(gt_masks, masks)) if g.any() and not m.any()]
    _log_unscored(proto, unscored, counts["scored_pixels"], counts["gt_pixels"])
    if not keep:
        logger.warning("depth protocol %s: no frame has a valid ground-truth pixel with a prediction", proto.name)
        return SequenceDepthResult(frames=0, metrics=dict.fromkeys(DEPTH_METRICS, float("nan")), **counts)
    result = SequenceDepthResult(frames=len(keep), metrics={}, **counts)
    aligned: list[np.ndarray]
    if proto.alignment == "sequence_median":
        s = _median_ratio(
            np.concatenate([preds[k][masks[k]] for k in keep]), np.concatenate([gts[k][masks[k]] for k in keep])
        )
        result.scales = [s]
        aligned = [p * s for p in preds]
    elif proto.alignment == "frame_median":
        result.scales = [_median_ratio(preds[k][masks[k]], gts[k][masks[k]]) for k in keep]
        aligned = list(preds)
        for k, s in zip(keep, result.scales):
            aligned[k] = preds[k] * s
    elif proto.alignment == "sequence_scale_shift_disparity":
        # the benchmark floors the prediction before inverting, then fits gt_disp ~ s * pred_disp + t
        disp_p = [1.0 / np.maximum(p, lo) for p in preds]
        x = torch.from_numpy(np.concatenate([disp_p[k][masks[k]] for k in keep]))
        y = torch.from_numpy(np.concatenate([1.0 / gts[k][masks[k]] for k in keep]))
        s, t = fit_scale_shift(x, y)
        result.scales, result.shift = [float(s)], float(t)
        aligned = [1.0 / np.maximum(float(s) * d + float(t), proto.disp_floor) for d in disp_p]
    else:
        aligned = list(preds)
    if not all(np.isfinite(result.scales)):
        logger.warning("depth protocol %s: alignment undefined (median prediction <= 0); frames score NaN", proto.name)
    result.per_frame = [_frame_metrics(aligned[k], gts[k], masks[k], lo, hi) for k in keep]
    result.metrics = {n: float(np.mean([m[n] for m in result.per_frame])) for n in DEPTH_METRICS}
    return result


def combine_sequences(results: Sequence[SequenceDepthResult], level: float = CI_LEVEL) -> dict:
    """Frame-weighted mean over sequences (each evaluated frame counts once); adds 'frames', 'sequences',
    'gt_frames', 'coverage' (scored / valid GT pixels over all sequences) and 'ci95' (Student-t intervals of those
    means over all the frames pooled, `metrics.metric_intervals`; the key keeps its name at any `level`)."""
    used = [r for r in results if r.frames > 0]
    total = sum(r.frames for r in used)
    out: dict = {}
    for n in DEPTH_METRICS:
        out[n] = float(sum(r.frames * r.metrics[n] for r in used) / total) if total else float("nan")
    out["frames"] = total
    out["sequences"] = len(used)
    out["gt_frames"] = sum(r.gt_frames for r in results)
    gt_pixels = sum(r.gt_pixels for r in results)
    out["coverage"] = sum(r.scored_pixels for r in results) / gt_pixels if gt_pixels else float("nan")
    pooled = [m for r in used for m in r.per_frame]
    if len(pooled) == total:
        out["ci95"] = _intervals(pooled, out, level)
    else:  # a result built without its per-frame metrics: the spread is unknown, so no interval is made up
        out["ci95"] = metric_intervals([], DEPTH_METRICS, level=level)
        out["ci95"].update(n=total, reason=f"per-frame metrics kept for {len(pooled)} of {total} frames")
        logger.warning("depth t-intervals: %s", out["ci95"]["reason"])
    return out


def evaluate_depth(
    sequences: Mapping[str, tuple[Sequence[np.ndarray], Sequence[np.ndarray]]],
    protocol: DepthProtocol | str,
    progress: Callable | None = None,
) -> tuple[dict[str, SequenceDepthResult], dict[str, float]]:
    """Evaluate several sequences under one protocol.

    Args:
        sequences: sequence id -> (preds, gts), each a list of (H, W) maps.
        protocol: a `DepthProtocol` or a built-in name.
        progress: optional wrapper of the iteration (e.g. tqdm).

    Returns:
        (per-sequence results, frame-weighted overall metrics).
    """
    items = sequences.items() if progress is None else progress(sequences.items())
    per_seq = {sid: evaluate_sequence(p, g, protocol) for sid, (p, g) in items}
    return per_seq, combine_sequences(list(per_seq.values()))
