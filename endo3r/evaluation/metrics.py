"""Depth and trajectory metrics: the monocular-depth set of Monodepth2 / EndoDAC and Sim(3)-aligned ATE."""

from __future__ import annotations

import numpy as np

DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
"""Names of the depth metrics, in table order."""


def depth_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    """AbsRel, SqRel, RMSE, RMSE log and delta < 1.25^k (k = 1, 2, 3) over valid pixels.

    Args:
        pred: (...) predicted depth, already aligned to the ground truth's scale.
        gt: (...) ground-truth depth, same shape; pixels <= 0 are unknown.
        valid: optional (...) bool mask ANDed with gt > 0 and finite pred > 0.

    Returns:
        The metrics; NaN for every metric when no pixel is valid.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must have the same shape")
    mask = (gt > 0) & np.isfinite(pred) & (pred > 0)
    if valid is not None:
        mask &= np.asarray(valid, dtype=bool)
    names = DEPTH_METRICS
    if not mask.any():
        return dict.fromkeys(names, float("nan"))
    p, g = pred[mask], gt[mask]
    ratio = np.maximum(p / g, g / p)
    values = (
        np.mean(np.abs(p - g) / g),
        np.mean((p - g) ** 2 / g),
        np.sqrt(np.mean((p - g) ** 2)),
        np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2)),
        *(np.mean(ratio < 1.25**k) for k in (1, 2, 3)),
    )
    return {n: float(v) for n, v in zip(names, values)}


def median_scale(pred: np.ndarray, gt: np.ndarray) -> float:
    """Scale s = median(gt) / median(pred) over pixels with gt > 0 and a finite pred > 0 (demo / bench checks).

    The evaluation protocols (`endo3r.evaluation.protocols`) take the medians over every valid-GT pixel instead,
    predictions <= 0 included, as the published code does; here such pixels are left out of both medians.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    mask = (gt > 0) & np.isfinite(pred) & (pred > 0)
    if not mask.any():
        raise ValueError("median_scale: no pixel is valid in both the prediction and the ground truth")
    return float(np.median(gt[mask]) / np.median(pred[mask]))


def ate_rmse(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, with_scale: bool = True) -> float:
    """Absolute trajectory error (RMSE of camera centres, GT units) after Sim(3) (or SE(3)) Umeyama alignment.

    Args:
        T_wc_pred: (N, 4, 4) estimated camera-to-world.
        T_wc_gt: (N, 4, 4) ground truth camera-to-world.
        with_scale: align with a scale (monocular predictions have an arbitrary one).
    """
    from endo3r.evaluation.pose import ate

    return ate(T_wc_pred, T_wc_gt, with_scale=with_scale)
