"""Trajectory metrics: Sim(3)-aligned ATE and RPE, the SfMLearner 5-frame snippet ATE, and evo checks.

All trajectories are (N, 4, 4) camera-to-world `T_wc`; lengths come out in the ground truth's units (mm inside the
project). The numpy/torch implementation is the one the evaluation reports; `evo_ate` / `evo_rpe` compute the same
numbers through `evo` (`main_ape.ape`, `main_rpe.rpe`) so the two can be compared on any trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from endo3r.geometry.align import umeyama_sim3

__all__ = [
    "PoseMetrics",
    "align_trajectory",
    "ate",
    "rpe",
    "snippet_ate",
    "pose_metrics",
    "evo_ate",
    "evo_rpe",
    "rotation_angle_deg",
]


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
    """
    pred, gt = _check_pair(T_wc_pred, T_wc_gt)
    if with_scale and np.ptp(pred[:, :3, 3], axis=0).max() == 0:
        # a camera that never moves has no scale to fit: the best Sim(3) collapses it onto the GT centroid
        s, R, t = 0.0, np.eye(3), gt[:, :3, 3].mean(0)
    else:
        s, R, t = umeyama_sim3(torch.from_numpy(pred[:, :3, 3]), torch.from_numpy(gt[:, :3, 3]), with_scale=with_scale)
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
    if delta < 1 or delta >= len(gt):
        raise ValueError(f"rpe: delta must be in 1..{len(gt) - 1} for {len(gt)} poses, got {delta}")
    if align:
        pred = align_trajectory(pred, gt, with_scale)
    i = np.arange(len(gt) - delta)
    rel_gt = _relative(gt, i, i + delta)
    rel_pred = _relative(pred, i, i + delta)
    E = np.zeros_like(rel_gt)
    E[:, :3, :3] = np.swapaxes(rel_gt[:, :3, :3], -1, -2) @ rel_pred[:, :3, :3]
    E[:, :3, 3] = np.einsum("nba,nb->na", rel_gt[:, :3, :3], rel_pred[:, :3, 3] - rel_gt[:, :3, 3])
    trans = np.linalg.norm(E[:, :3, 3], axis=-1)
    rot = rotation_angle_deg(E[:, :3, :3])
    return {
        "rpe_trans_rmse": float(np.sqrt(np.mean(trans**2))),
        "rpe_trans_mean": float(np.mean(trans)),
        "rpe_rot_deg_rmse": float(np.sqrt(np.mean(rot**2))),
        "rpe_rot_deg_mean": float(np.mean(rot)),
    }


def snippet_ate(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, track_length: int = 5) -> dict[str, float]:
    """SfMLearner / Monodepth2 / AF-SfMLearner / EndoDAC snippet ATE (their `evaluate_pose.py`).

    For every start frame i (0 .. N-2) the snippet is frames i .. i+track_length-1 (shorter at the end), both
    trajectories expressed in frame i's camera (so they start at the origin), the prediction scaled by the
    least-squares factor sum(gt . pred) / sum(pred^2) (no rotation alignment), and the snippet error is
    sqrt(sum ||s pred - gt||^2) / n with n the snippet's frame count (the published sqrt(sum)/N, not an RMSE).
    The rotation error of a snippet is the mean angle between GT and predicted frame-to-frame rotations.

    Args:
        T_wc_pred: (N, 4, 4) estimated camera-to-world, N >= 2.
        T_wc_gt: (N, 4, 4) ground-truth camera-to-world.
        track_length: frames per snippet (5 in the published protocol).

    Returns:
        {'snippet_ate_mean', 'snippet_ate_std', 'snippet_re_deg_mean', 'snippets'}.
    """
    pred, gt = _check_pair(T_wc_pred, T_wc_gt)
    n = len(gt)
    if n < 2 or track_length < 2:
        raise ValueError(f"snippet_ate needs >= 2 poses and track_length >= 2, got {n} and {track_length}")
    ates, res = [], []
    for i in range(n - 1):
        j = np.arange(i, min(i + track_length, n))
        xyz_pred = _relative(pred, np.full(len(j), i), j)[:, :3, 3]
        xyz_gt = _relative(gt, np.full(len(j), i), j)[:, :3, 3]
        den = float(np.sum(xyz_pred**2))
        scale = float(np.sum(xyz_gt * xyz_pred)) / den if den > 0 else 0.0
        ates.append(np.sqrt(np.sum((scale * xyz_pred - xyz_gt) ** 2)) / len(j))
        step_gt = _relative(gt, j[:-1], j[1:])[:, :3, :3]
        step_pred = _relative(pred, j[:-1], j[1:])[:, :3, :3]
        res.append(np.mean(rotation_angle_deg(step_gt @ np.swapaxes(step_pred, -1, -2))))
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
    """Mean snippet rotation error in degrees."""
    frames: int
    """Number of poses compared."""


def pose_metrics(T_wc_pred: np.ndarray, T_wc_gt: np.ndarray, track_length: int = 5) -> PoseMetrics:
    """ATE, RPE (delta 1 frame) and snippet ATE for one sequence (N >= 3 poses)."""
    pred, gt = _check_pair(T_wc_pred, T_wc_gt)
    r = rpe(pred, gt, delta=1)
    s = snippet_ate(pred, gt, track_length)
    return PoseMetrics(
        ate=ate(pred, gt),
        rpe_trans=r["rpe_trans_rmse"],
        rpe_rot_deg=r["rpe_rot_deg_rmse"],
        snippet_ate=s["snippet_ate_mean"],
        snippet_ate_std=s["snippet_ate_std"],
        snippet_re_deg=s["snippet_re_deg_mean"],
        frames=len(gt),
    )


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
