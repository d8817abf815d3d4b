"""Trajectory metrics: Sim(3)-aligned ATE and RPE, the SfMLearner 5-frame snippet ATE, and evo checks.

All trajectories are (N, 4, 4) camera-to-world `T_wc`; lengths come out in the ground truth's units (mm inside the
project). The numpy/torch implementation is the one the evaluation reports; `evo_ate` / `evo_rpe` compute the same
numbers through `evo` (`main_ape.ape`, `main_rpe.rpe`) so the two can be compared on any trajectory.

Intervals (`PoseErrors.intervals`, `pool_pose_intervals`): the 95% Student-t interval of each pose number that is
an average over separate units, in the `ci95` record shape of the depth metrics (`metrics.metric_intervals`):

- `snippet_ate`, `snippet_re_deg`: over the snippets, the published protocol's own unit (it reports mean and std
  over snippets).
- `rpe_trans`, `rpe_rot_deg`: over the frame pairs. They are RMSEs, sqrt(mean of e^2) over the pairs' errors e, so
  the t-interval is that of the mean of e^2, carried to the RMSE to first order (delta method): half-width
  h / (2 RMSE) for the MSE half-width h (0 when every error is 0). Over several sequences the printed RPE is the
  frame-weighted mean of their RMSEs, so its interval is that of this weighted mean (`pool_pose_intervals`).
- `ate`: none. It is the RMSE of residuals left by one Sim(3) fitted to all the frames at once: the residuals are
  not separate samples (the 7-parameter fit uses them all, and drift makes neighbours move together), so a
  t-interval over frames would claim a precision the number does not have.

Snippets overlap (each frame is in up to 5) and neighbouring pairs share frames, so these intervals, like
EndoDAC's depth ones, show the spread of the units rather than the uncertainty of independent samples. `lo` stops
at 0 (errors are never negative); `half_width` is the symmetric one printed as `± hw`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from endo3r.evaluation.metrics import CI_LEVEL, student_t_ppf, t_interval_from_moments
from endo3r.geometry.align import umeyama_sim3

__all__ = [
    "POSE_METRICS",
    "PoseErrors",
    "StillGroundTruth",
    "PoseMetrics",
    "pose_errors",
    "pool_pose_intervals",
    "align_trajectory",
    "ate",
    "rpe",
    "snippet_ate",
    "pose_metrics",
    "evo_ate",
    "evo_rpe",
    "rotation_angle_deg",
]


class StillGroundTruth(ValueError):
    """The ground-truth camera centre never moves: no Sim(3) scale to score any estimate against. The data's
    failure, not the method's, so a caller can tell it from the other ValueErrors (a bad shape, a snippet length)."""


def _check_pair(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(T_wc_pred, dtype=np.float64)
    gt = np.asarray(T_wc_gt, dtype=np.float64)
    if pred.ndim != 3 or pred.shape[1:] != (4, 4) or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"trajectories must be (N, 4, 4) T_wc, got {pred.shape} and {gt.shape}")
    if pred.shape[0] != gt.shape[0]:
        raise ValueError(f"trajectories differ in length: {pred.shape[0]} predicted vs {gt.shape[0]} ground truth")
    if not (np.isfinite(pred).all() and np.isfinite(gt).all()):
        raise ValueError("trajectories contain non-finite values")
    return pred, gt


_STILL = 1e-12
"""Spread of the GT camera centres, relative to their magnitude, below which they count as one point (rounding)."""


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Geodesic angle of rotation matrices, degrees.

    Args:
        R: (..., 3, 3) rotations.

    Returns:
        (...) angles in [0, 180].
    """
    R = np.asarray(R, dtype=np.float64)
    # sin from the skew part and cos from the trace: atan2 keeps precision near 0 and 180 degrees
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin2 = np.linalg.norm(skew, axis=-1)
    cos2 = np.trace(R, axis1=-2, axis2=-1) - 1.0
    return np.degrees(np.arctan2(sin2, cos2))


def align_trajectory(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """Move the predicted trajectory onto the ground truth by Umeyama on the camera centres.

    The aligned pose is [R_a R_i, s R_a t_i + t_a]: the rotations turn with the alignment and the scale only
    touches translations, as evo's `PosePath3D.align(correct_scale=True)` does.

    Args:
        T_wc_pred: (N, 4, 4) estimated camera-to-world, N >= 3.
        T_wc_gt: (N, 4, 4) ground-truth camera-to-world.
        with_scale: Sim(3) (monocular: arbitrary scale) or SE(3).

    Returns:
        (N, 4, 4) aligned estimate (rotation part orthonormal); a stationary estimate under Sim(3) collapses to
        the GT centroid (scale 0).

    Raises:
        ValueError: fewer than 3 poses; StillGroundTruth (a ValueError): (Sim(3)) ground-truth centres that never
            move.
    """
    pred, gt = _check_pair(T_wc_pred, T_wc_gt)
    if len(gt) < 3:  # Umeyama needs 3 centres; one pose "aligned" exactly and scored a perfect 0
        raise ValueError(f"trajectory alignment needs >= 3 poses, got {len(gt)}")
    centres = gt[:, :3, 3]
    if with_scale and np.ptp(centres, axis=0).max() <= _STILL * max(1.0, float(np.abs(centres).max())):
        # Every Sim(3) fit onto one point has scale 0: any estimate would score ATE = RPE-trans = 0 (evo refuses
        # this too, "degenerate covariance rank"). SE(3) stays defined: it only moves the estimate rigidly.
        raise StillGroundTruth(
            "the ground-truth camera centre never moves (the camera only turns, or is held still): a Sim(3) "
            "alignment has no scale to fit, so ATE / RPE translation would be 0 for any estimate"
        )
    # an estimate that never moves has no scale to fit: umeyama_sim3 collapses it onto the GT centroid (s = 0, R = I)
    s, R, t = umeyama_sim3(torch.from_numpy(pred[:, :3, 3]), torch.from_numpy(centres), with_scale=with_scale)
    s, R, t = float(s), R.numpy(), t.numpy()
    out = pred.copy()
    out[:, :3, :3] = R @ pred[:, :3, :3]
    out[:, :3, 3] = s * pred[:, :3, 3] @ R.T + t
    return out


def ate(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, with_scale: bool = True) -> float:
    """Absolute trajectory error: RMSE of camera centres after Sim(3) (or SE(3)) alignment, GT units.

    Args:
        T_wc_pred: (N, 4, 4) estimated camera-to-world, N >= 3.
        T_wc_gt: (N, 4, 4) ground-truth camera-to-world.
        with_scale: align with a scale.
    """
    aligned = align_trajectory(T_wc_pred, T_wc_gt, with_scale)
    err = aligned[:, :3, 3] - np.asarray(T_wc_gt, dtype=np.float64)[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=-1))))


def _relative(T: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """inv(T[i]) @ T[j] for rigid T, (M, 4, 4)."""
    Ri, ti = T[i, :3, :3], T[i, :3, 3]
    out = np.zeros((len(i), 4, 4))
    out[:, :3, :3] = np.swapaxes(Ri, -1, -2) @ T[j, :3, :3]
    out[:, :3, 3] = np.einsum("nba,nb->na", Ri, T[j, :3, 3] - ti)
    out[:, 3, 3] = 1.0
    return out


def _rpe_pair_errors(pred: np.ndarray, gt: np.ndarray, delta: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pair (i, i + delta) of checked, already aligned trajectories: translation error (GT units) and rotation
    error (degrees) of E = inv(inv(Q_i) Q_j) inv(P_i) P_j, each (N - delta,)."""
    if delta < 1 or delta >= len(gt):
        raise ValueError(f"rpe: delta must be in 1..{len(gt) - 1} for {len(gt)} poses, got {delta}")
    i = np.arange(len(gt) - delta)
    rel_gt = _relative(gt, i, i + delta)
    rel_pred = _relative(pred, i, i + delta)
    rot_err = np.swapaxes(rel_gt[:, :3, :3], -1, -2) @ rel_pred[:, :3, :3]
    trans_err = np.einsum("nba,nb->na", rel_gt[:, :3, :3], rel_pred[:, :3, 3] - rel_gt[:, :3, 3])
    return np.linalg.norm(trans_err, axis=-1), rotation_angle_deg(rot_err)


def rpe(
    T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, delta: int = 1, align: bool = True, with_scale: bool = True
) -> dict[str, float]:
    """Relative pose error over all pairs (i, i + delta), after optional Sim(3) alignment (evo's convention).

    Per pair E = inv(inv(Q_i) Q_j) inv(P_i) P_j with Q the ground truth and P the (aligned) estimate; the
    translation error is ||t(E)|| (GT units), the rotation error the angle of R(E) in degrees.

    Args:
        T_wc_pred: (N, 4, 4) estimated camera-to-world.
        T_wc_gt: (N, 4, 4) ground-truth camera-to-world.
        delta: frame distance of a pair, >= 1.
        align: Umeyama-align the estimate first (needs N >= 3).
        with_scale: Sim(3) rather than SE(3) when aligning.

    Returns:
        {'rpe_trans_rmse', 'rpe_trans_mean', 'rpe_rot_deg_rmse', 'rpe_rot_deg_mean'}.
    """
    pred, gt = _check_pair(T_wc_pred, T_wc_gt)
    if align:
        pred = align_trajectory(pred, gt, with_scale)
    trans, rot = _rpe_pair_errors(pred, gt, delta)
    return {
        "rpe_trans_rmse": float(np.sqrt(np.mean(trans**2))),
        "rpe_trans_mean": float(np.mean(trans)),
        "rpe_rot_deg_rmse": float(np.sqrt(np.mean(rot**2))),
        "rpe_rot_deg_mean": float(np.mean(rot)),
    }


def _snippet_errors(pred: np.ndarray, gt: np.ndarray, track_length: int) -> tuple[np.ndarray, np.ndarray]:
    """Per snippet (start frame 0 .. N-3) of checked trajectories: its ATE and mean rotation error (degrees),
    each (N - 2,); see `snippet_ate`."""
    n = len(gt)
    if n < 3 or track_length < 2:
        raise ValueError(
            f"snippet_ate needs >= 3 poses (N - 2 snippets) and track_length >= 2, got {n} poses and "
            f"track_length {track_length}"
        )
    ates, res = np.zeros(n - 2), np.zeros(n - 2)
    # The reference loops over range(num_frames - 1) with num_frames its count of RELATIVE poses (N - 1): the last
    # pair is never a snippet of its own.
    for i in range(n - 2):
        j = np.arange(i, min(i + track_length, n))
        # The reference accumulates local poses from an identity origin ("cumulative" in notes/data.md 3.3); the
        # notes do not record the order of that product. inv(T_i) T_j is the accumulation that telescopes;
        # right-multiplying Monodepth2-style T_{k<-k-1} does not, and gives slightly other snippet ATEs.
        # Kept as is until the notes settle it; the rotation error uses the same poses.
        rel_pred = _relative(pred, np.full(len(j), i), j)
        rel_gt = _relative(gt, np.full(len(j), i), j)
        xyz_pred, xyz_gt = rel_pred[:, :3, 3], rel_gt[:, :3, 3]
        den = float(np.sum(xyz_pred**2))
        scale = float(np.sum(xyz_gt * xyz_pred)) / den if den > 0 else 0.0
        ates[i] = np.sqrt(np.sum((scale * xyz_pred - xyz_gt) ** 2)) / len(j)
        # angles of R_gt R_pred^-1 of the accumulated snippet rotations, the identity entry included (compute_re)
        res[i] = np.mean(rotation_angle_deg(rel_gt[:, :3, :3] @ np.swapaxes(rel_pred[:, :3, :3], -1, -2)))
    return ates, res


def snippet_ate(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, track_length: int = 5) -> dict[str, float]:
    """SfMLearner / Monodepth2 / AF-SfMLearner / EndoDAC snippet ATE (their `evaluate_pose.py`).

    For every start frame i (0 .. N-3, so N - 2 snippets) the snippet is frames i .. i+track_length-1 (shorter at
    the end, down to 3 frames), both trajectories expressed in frame i's camera (so they start at the origin), the
    prediction scaled by the least-squares factor sum(gt . pred) / sum(pred^2) (no rotation alignment), and the
    snippet error is sqrt(sum ||s pred - gt||^2) / n with n the snippet's frame count (the published sqrt(sum)/N,
    not an RMSE).
    The count follows AF-SfMLearner / EndoDAC: their loop `range(num_frames - 1)` counts relative poses (N - 1 of
    them), so the last frame pair is never a 2-frame snippet of its own (Monodepth2, counting frames, has N - 1).

    The rotation error of a snippet is that of their `compute_re`: over the snippet's n accumulated poses (the
    first the identity) the angle of R_gt R_pred^-1, arctan2(||s||, trace - 1) with s the skew vector of
    R - R^T, averaged over the n entries. For a rotation by theta about a unit axis a, R - R^T = 2 sin(theta) [a]x,
    so ||s|| = 2 sin(theta) >= 0 whatever the order and signs in which s lists its entries, trace - 1 =
    2 cos(theta), and the arctan2 is theta in [0, pi] (`rotation_angle_deg`). Degrees: the reference code
    returns radians (notes/data.md 3.3), but the notes record no published table of this RE, and this project's
    pose numbers (and the paper's RPE_r) are degrees; multiply by pi / 180 to compare with the raw script.

    Args:
        T_wc_pred: (N, 4, 4) estimated camera-to-world, N >= 3.
        T_wc_gt: (N, 4, 4) ground-truth camera-to-world.
        track_length: frames per snippet (5 in the published protocol), >= 2.

    Returns:
        {'snippet_ate_mean', 'snippet_ate_std', 'snippet_re_deg_mean', 'snippets' (N - 2)}.

    Raises:
        ValueError: fewer than 3 poses or track_length < 2.
    """
    pred, gt = _check_pair(T_wc_pred, T_wc_gt)
    ates, res = _snippet_errors(pred, gt, track_length)
    return {
        "snippet_ate_mean": float(np.mean(ates)),
        "snippet_ate_std": float(np.std(ates)),
        "snippet_re_deg_mean": float(np.mean(res)),
        "snippets": len(ates),
    }


@dataclass
class PoseMetrics:
    """The pose numbers of one sequence (GT length units, degrees)."""

    ate: float
    """Sim(3)-aligned ATE RMSE."""
    rpe_trans: float
    """Sim(3)-aligned RPE translation RMSE, delta = 1 frame."""
    rpe_rot_deg: float
    """Sim(3)-aligned RPE rotation RMSE in degrees, delta = 1 frame."""
    snippet_ate: float
    """Mean 5-frame snippet ATE (SfMLearner protocol)."""
    snippet_ate_std: float
    """Standard deviation of the snippet ATEs."""
    snippet_re_deg: float
    """Mean snippet rotation error in degrees (AF-SfMLearner `compute_re`, see `snippet_ate`)."""
    frames: int
    """Number of poses compared."""


POSE_METRICS = ("ate", "rpe_trans", "rpe_rot_deg", "snippet_ate", "snippet_re_deg")
"""Names of the pose metrics a sequence reports (the `PoseMetrics` fields they fill), in table order."""

_INTERVAL_SAMPLES = {
    "rpe_trans": "squared translation error per frame pair (delta method to the RMSE)",
    "rpe_rot_deg": "squared rotation error (deg^2) per frame pair (delta method to the RMSE)",
    "snippet_ate": "ATE per snippet",
    "snippet_re_deg": "mean rotation error (deg) per snippet",
}
"""Pose metric -> the per-unit value its t-interval is over (metrics left out have no interval)."""

_RMSE_METRICS = ("rpe_trans", "rpe_rot_deg")
"""Metrics that are the square root of the mean of their samples."""

ATE_NO_INTERVAL = (
    "ate: no interval; one Sim(3) is fitted to every frame at once, so its per-frame residuals are not separate "
    "samples (see endo3r.evaluation.pose)"
)
"""The `reason` a pose `ci95` record gives for the ATE's missing interval."""


@dataclass
class PoseErrors:
    """The per-unit errors of one sequence, from which its `PoseMetrics` and their t-intervals follow."""

    ate_residual: np.ndarray
    """(N,) distance between each Sim(3)-aligned predicted camera centre and the GT one (GT units)."""
    rpe_trans: np.ndarray
    """(N-1,) RPE translation error of each 1-frame pair (GT units)."""
    rpe_rot_deg: np.ndarray
    """(N-1,) RPE rotation error of each 1-frame pair (degrees)."""
    snippet_ate: np.ndarray
    """(N-2,) ATE of each snippet (start frames 0 .. N-3, SfMLearner / EndoDAC protocol)."""
    snippet_re_deg: np.ndarray
    """(N-2,) rotation error of each snippet: mean angle over its accumulated poses (degrees)."""

    def metrics(self) -> PoseMetrics:
        """The sequence's pose numbers (RMSEs for ATE and RPE, means over snippets)."""
        return PoseMetrics(
            ate=float(np.sqrt(np.mean(self.ate_residual**2))),
            rpe_trans=float(np.sqrt(np.mean(self.rpe_trans**2))),
            rpe_rot_deg=float(np.sqrt(np.mean(self.rpe_rot_deg**2))),
            snippet_ate=float(np.mean(self.snippet_ate)),
            snippet_ate_std=float(np.std(self.snippet_ate)),
            snippet_re_deg=float(np.mean(self.snippet_re_deg)),
            frames=len(self.ate_residual),
        )

    def samples(self) -> dict[str, np.ndarray]:
        """Metric -> (n,) the values its t-interval is over (squared errors for the RMSE metrics)."""
        out = {name: np.asarray(getattr(self, name), dtype=np.float64) for name in _INTERVAL_SAMPLES}
        return {name: v**2 if name in _RMSE_METRICS else v for name, v in out.items()}

    def intervals(self, means: Mapping[str, float] | None = None, level: float = CI_LEVEL) -> dict:
        """The sequence's pose `ci95` record (see `pool_pose_intervals` for its shape).

        Args:
            means: the printed values the intervals centre on; None = this sequence's own `metrics()`.
            level: confidence level.
        """
        if means is None:
            own = self.metrics()
            means = {k: getattr(own, k) for k in POSE_METRICS}
        return _interval_record({k: _moments(v) for k, v in self.samples().items()}, means, level)


def _moments(values: np.ndarray) -> dict:
    """{'n', 'mean', 'std' (ddof=1; 0.0 for a single value, None for none)} of a 1-D sample."""
    n = int(values.size)
    return {
        "n": n,
        "mean": float(np.mean(values)) if n else None,
        "std": float(np.std(values, ddof=1)) if n >= 2 else 0.0 if n == 1 else None,
    }


def _pool_moments(parts: Sequence[Mapping]) -> dict:
    """The moments of the union of samples given by their moments (exact: within- plus between-sample squares)."""
    used = [p for p in parts if p["n"]]
    n = sum(p["n"] for p in used)
    if n == 0:
        return {"n": 0, "mean": None, "std": None}
    mean = sum(p["n"] * p["mean"] for p in used) / n
    squares = sum((p["n"] - 1) * p["std"] ** 2 + p["n"] * (p["mean"] - mean) ** 2 for p in used)
    return {"n": n, "mean": mean, "std": math.sqrt(squares / (n - 1)) if n >= 2 else 0.0}


def _bounds(centre: float, half: float) -> dict:
    """{'half_width', 'lo', 'hi'}; `lo` stops at 0, since an error is never negative (a symmetric half-width
    near 0 would reach below it)."""
    return {"half_width": half, "lo": max(0.0, centre - half), "hi": centre + half}


def _interval_record(moments: Mapping[str, Mapping], means: Mapping[str, float], level: float) -> dict:
    """A JSON-ready pose `ci95` record from each interval metric's sample moments, centred on `means`."""
    record: dict = {"level": level, "n": None, "t": None, "quantile": None, "reason": None, "metrics": {}}
    record["metrics"]["ate"] = None
    reasons = [ATE_NO_INTERVAL]
    counts = set()
    for name, m in moments.items():
        counts.add(m["n"])
        ci = None if m["mean"] is None else t_interval_from_moments(m["n"], m["mean"], m["std"], level)
        centre = None if means.get(name) is None else float(means[name])
        if ci is None or centre is None or not math.isfinite(centre):
            record["metrics"][name] = None
            reasons.append(f"{name}: {m['n']} value(s) or a non-finite value or centre: no t-interval")
            continue
        half = ci.half_width
        if name in _RMSE_METRICS:
            # d sqrt(x) = dx / (2 sqrt(x)); an MSE of 0 means every error is 0, so the RMSE has no spread either
            rms = math.sqrt(ci.mean)
            half = half / (2.0 * rms) if rms > 0 else 0.0
        record["t"], record["quantile"] = ci.t, ci.quantile
        record["metrics"][name] = _bounds(centre, half)
    record["metrics"] = {k: record["metrics"][k] for k in POSE_METRICS}
    record["n"] = counts.pop() if len(counts) == 1 else None
    if record["n"] is None:  # metrics over different unit counts: one shared t would be wrong
        record["t"] = None
    record["reason"] = "; ".join(reasons)
    record["samples"] = {name: {**moments[name], "of": _INTERVAL_SAMPLES[name]} for name in moments}
    return record


def pool_pose_intervals(
    records: Sequence[Mapping],
    means: Mapping[str, float],
    level: float = CI_LEVEL,
    weights: Sequence[float] | None = None,
) -> dict:
    """The pose `ci95` record of several sequences together.

    Snippet metrics: every sequence's snippets join one sample, as the frames of all sequences do for the depth
    intervals; half-widths are never averaged. The pooled moments are exact (each record keeps its sample's n,
    mean and std), so the interval equals a t-interval over the concatenated snippet values, centred on the
    printed overall value (`means`, frame-weighted over sequences), which differs from the pooled snippet mean
    by the weights only (a sequence of N frames has N - 2 snippets).

    RPE (an RMSE per sequence): the printed overall is the frame-weighted mean of the sequences' RMSEs, not the
    RMSE of all pairs pooled (which is larger whenever the sequences differ), so its half-width is that of this
    weighted mean: t * sqrt(sum_i w_i^2 var_i), var_i = s_i^2 / (4 n_i MSE_i) the delta-method variance of
    sequence i's RMSE (n_i pairs, mean MSE_i and std s_i of their squared errors), t at the Welch-Satterthwaite
    degrees of freedom (recorded with it as the entry's 't' and 'df'); none when a weighted sequence has < 2 pairs.

    Args:
        records: per-sequence `PoseErrors.intervals` records.
        means: metric -> the overall value printed for it.
        level: confidence level.
        weights: each record's weight in the printed overall (its frame count); None = n + 1 (the frames of a
            sequence with n pairs).

    Returns:
        {'level', 'n' (units per metric when they agree, else None: a sequence of N frames has N - 2 snippets
        but N - 1 pairs, so a trajectory's record has None and each metric's count is in 'samples'), 't',
        'quantile', 'reason' (why a metric has no interval: the ATE never has one), 'metrics': {name:
        {'half_width', 'lo', 'hi'} or None for every name of `POSE_METRICS`}, 'samples': {name: {'n', 'mean',
        'std', 'of'}} (the moments it was built from)}.

    Raises:
        ValueError: a record without 'samples' (one written before pose intervals existed).
    """
    for k, rec in enumerate(records):
        if not isinstance(rec.get("samples"), Mapping) or set(rec["samples"]) != set(_INTERVAL_SAMPLES):
            raise ValueError(
                f"pool_pose_intervals: record {k} has no 'samples' moments for {sorted(_INTERVAL_SAMPLES)}"
            )
    pooled = {name: _pool_moments([rec["samples"][name] for rec in records]) for name in _INTERVAL_SAMPLES}
    out = _interval_record(pooled, means, level)
    if weights is not None and len(weights) != len(records):
        raise ValueError(f"pool_pose_intervals: {len(weights)} weights for {len(records)} records")
    for name in _RMSE_METRICS:
        entry, parts = out["metrics"].get(name), [rec["samples"][name] for rec in records]
        if entry is None:
            continue
        w = np.asarray(weights if weights is not None else [p["n"] + 1 for p in parts], dtype=np.float64)
        w = w / w.sum()
        if any(wi > 0 and p["n"] < 2 for wi, p in zip(w, parts, strict=True)):
            # a weighted sequence whose RMSE has no variance estimate would silently narrow the interval
            out["metrics"][name] = None
            out["reason"] += f"; {name}: a weighted sequence has fewer than 2 frame pairs: no t-interval"
            continue
        # delta-method variance of each sequence's RMSE, s^2 / (4 n MSE), weighted as the printed mean weights it;
        # an MSE of 0 (every error 0) gives that RMSE no spread
        v = [wi**2 * p["std"] ** 2 / (4.0 * p["n"] * p["mean"]) if p["mean"] else 0.0 for wi, p in zip(w, parts)]
        total = float(sum(v))
        if total == 0.0:
            out["metrics"][name] = {**_bounds(float(means[name]), 0.0), "t": None, "df": None}
            continue
        # Welch-Satterthwaite: short sequences with large weights have few degrees of freedom, the pooled pair
        # count would overstate them
        df = total**2 / sum(vi**2 / (p["n"] - 1) for vi, p in zip(v, parts) if vi > 0)
        t, _ = student_t_ppf(0.5 * (1.0 + level), df)
        out["metrics"][name] = {**_bounds(float(means[name]), t * math.sqrt(total)), "t": t, "df": df}
    return out


def pose_errors(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, track_length: int = 5) -> PoseErrors:
    """Per-frame ATE residuals, per-pair RPE (delta 1 frame, Sim(3)-aligned) and per-snippet errors (N >= 3).

    Raises:
        ValueError: fewer than 3 poses (the caller, `evaluate`, skips such sequences' pose metrics), a track_length
            < 2; StillGroundTruth (a ValueError): a ground-truth camera centre that never moves.
    """
    pred, gt = _check_pair(T_wc_pred, T_wc_gt)
    if len(gt) < 3:
        raise ValueError(f"pose metrics need >= 3 poses (a Sim(3) fit and N - 2 >= 1 snippets), got {len(gt)}")
    aligned = align_trajectory(pred, gt)
    trans, rot = _rpe_pair_errors(aligned, gt, 1)
    ates, res = _snippet_errors(pred, gt, track_length)
    return PoseErrors(
        ate_residual=np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=-1),
        rpe_trans=trans,
        rpe_rot_deg=rot,
        snippet_ate=ates,
        snippet_re_deg=res,
    )


def pose_metrics(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, track_length: int = 5) -> PoseMetrics:
    """ATE, RPE (delta 1 frame) and snippet ATE for one sequence (N >= 3 poses)."""
    return pose_errors(T_wc_pred, T_wc_gt, track_length).metrics()


def _evo_paths(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray):
    from evo.core.trajectory import PosePath3D

    pred, gt = _check_pair(T_wc_pred, T_wc_gt)
    return PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(pred))


def evo_ate(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, with_scale: bool = True) -> float:
    """ATE RMSE computed by evo (`main_ape.ape`, translation part, Umeyama alignment) for cross-checking `ate`."""
    from evo.core.metrics import PoseRelation
    from evo.main_ape import ape

    ref, est = _evo_paths(T_wc_pred, T_wc_gt)
    result = ape(ref, est, PoseRelation.translation_part, align=True, correct_scale=with_scale)
    return float(result.stats["rmse"])


def evo_rpe(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, delta: int = 1, with_scale: bool = True) -> dict[str, float]:
    """RPE translation / rotation (deg) RMSE computed by evo (`main_rpe.rpe`, all pairs, aligned) like `rpe`."""
    from evo.core.metrics import PoseRelation, Unit
    from evo.main_rpe import rpe as evo_rpe_fn

    out = {}
    relations = {"rpe_trans_rmse": PoseRelation.translation_part, "rpe_rot_deg_rmse": PoseRelation.rotation_angle_deg}
    for key, relation in relations.items():
        ref, est = _evo_paths(T_wc_pred, T_wc_gt)  # evo aligns in place: fresh copies per call
        result = evo_rpe_fn(
            ref,
            est,
            relation,
            delta=delta,
            delta_unit=Unit.frames,
            all_pairs=True,
            align=True,
            correct_scale=with_scale,
        )
        out[key] = float(result.stats["rmse"])
    return out
