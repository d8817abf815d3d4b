"""Pose metrics against analytic values and against evo (endo3r.evaluation.pose)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endo3r.evaluation.metrics import ate_rmse
from endo3r.evaluation.pose import (
    ate,
    evo_ate,
    evo_rpe,
    pose_errors,
    pose_metrics,
    rotation_angle_deg,
    rpe,
    snippet_ate,
)


def _trajectory(n, seed):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.3).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(size=(n, 3)) * 2.0, axis=0)
    return T


def _sim3(T, s, R, t):
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    return out


def _noisy(gt, seed, rot_sigma=0.05, trans_sigma=0.5):
    rng = np.random.default_rng(seed)
    pred = gt.copy()
    pred[:, :3, 3] += rng.normal(size=(len(gt), 3)) * trans_sigma
    pred[:, :3, :3] = pred[:, :3, :3] @ Rotation.from_rotvec(rng.normal(size=(len(gt), 3)) * rot_sigma).as_matrix()
    return pred


def test_sim3_transformed_gt_has_zero_error():
    gt = _trajectory(12, 0)
    R = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    pred = _sim3(gt, 0.013, R, np.array([5.0, -2.0, 40.0]))
    assert ate(pred, gt) < 1e-9 and ate_rmse(pred, gt) < 1e-9
    r = rpe(pred, gt)
    assert r["rpe_trans_rmse"] < 1e-9 and r["rpe_rot_deg_rmse"] < 1e-6
    m = pose_metrics(pred, gt)
    assert m.snippet_ate < 1e-9 and m.snippet_re_deg < 1e-6 and m.frames == 12
    assert ate(pred, gt, with_scale=False) > 1.0  # without the scale the 0.013 shrink is an error


def test_known_translation_noise():
    rng = np.random.default_rng(1)
    n = 30
    gt = _trajectory(n, 1)
    X = gt[:, :3, 3] - gt[:, :3, 3].mean(0)
    # noise orthogonal to the constant and to every GT coordinate: the best rotation stays I and the centroid fixed
    basis = np.linalg.qr(np.column_stack([np.ones(n), X]))[0]
    E = rng.normal(size=(n, 3))
    E -= basis @ (basis.T @ E)
    E *= 0.8 / math.sqrt(np.mean(np.sum(E**2, 1)))  # RMS 0.8 mm
    pred = gt.copy()
    pred[:, :3, 3] += E
    assert ate(pred, gt, with_scale=False) == pytest.approx(0.8, rel=1e-9)
    # Sim(3): s = |X|^2 / (|X|^2 + |E|^2) and the residual (s-1) X + s E has orthogonal parts
    x2, e2 = np.sum(X**2), np.sum(E**2)
    s = x2 / (x2 + e2)
    expected = math.sqrt(((s - 1) ** 2 * x2 + s**2 * e2) / n)
    assert ate(pred, gt) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_matches_evo_on_random_trajectories(seed):
    gt = _trajectory(25, seed)
    R = Rotation.from_rotvec([0.2 * seed, 0.5, -0.4]).as_matrix()
    pred = _sim3(_noisy(gt, seed + 10), 2.5, R, np.array([1.0, 2.0, 3.0]))
    assert ate(pred, gt) == pytest.approx(evo_ate(pred, gt), abs=1e-6)
    assert ate(pred, gt, with_scale=False) == pytest.approx(evo_ate(pred, gt, with_scale=False), abs=1e-6)
    for delta in (1, 3):
        ours, theirs = rpe(pred, gt, delta=delta), evo_rpe(pred, gt, delta=delta)
        assert ours["rpe_trans_rmse"] == pytest.approx(theirs["rpe_trans_rmse"], abs=1e-6)
        assert ours["rpe_rot_deg_rmse"] == pytest.approx(theirs["rpe_rot_deg_rmse"], abs=1e-6)


def _positions(xyz, rotations=None):
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, 3] = xyz
    if rotations is not None:
        T[:, :3, :3] = rotations
    return T


def test_snippet_ate_hand_made():
    gt = _positions([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    pred = _positions([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 1]])
    # 4 frames: start frames 0 .. N-3 = 0, 1 (the last pair, frames 2-3, is no snippet of its own)
    # snippet 0 (frames 0-3): scale (0 + 1 + 2 + 3) / (0 + 1 + 2 + 3) = 1, residuals 0, 0, (-1, 1, 0), (-2, 1, 1)
    #   -> sqrt(2 + 6) / 4 = sqrt(2) / 2
    # snippet 1 (frames 1-3, in frame 1): pred (0,0,0), (0,1,0), (0,1,1) vs gt (0,0,0), (1,0,0), (2,0,0): gt . pred
    #   = 0 -> scale 0, residual -gt -> sqrt(1 + 4) / 3 = sqrt(5) / 3
    out = snippet_ate(pred, gt)
    assert out["snippets"] == 2
    assert out["snippet_ate_mean"] == pytest.approx((math.sqrt(2) / 2 + math.sqrt(5) / 3) / 2, rel=1e-12)
    assert out["snippet_ate_std"] == pytest.approx(abs(math.sqrt(2) / 2 - math.sqrt(5) / 3) / 2, rel=1e-12)
    assert out["snippet_re_deg_mean"] == pytest.approx(0.0)
    # a doubled trajectory is only a scale: zero error
    doubled = _positions(2 * gt[:, :3, 3])
    assert snippet_ate(doubled, gt)["snippet_ate_mean"] == pytest.approx(0.0, abs=1e-12)


def test_snippet_ate_needs_three_poses():
    gt = _positions([[0, 0, 0], [1, 0, 0]])
    with pytest.raises(ValueError, match=r"snippet_ate needs >= 3 poses .* got 2 poses"):
        snippet_ate(gt, gt)
    with pytest.raises(ValueError, match=r"pose metrics need >= 3 poses .* got 2"):
        pose_metrics(gt, gt)
    with pytest.raises(ValueError, match="track_length 1"):
        snippet_ate(_positions(np.zeros((4, 3))), _positions(np.zeros((4, 3))), track_length=1)


def test_snippet_rotation_error():
    Rz = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    zero = np.zeros((3, 3))
    gt = _positions(zero)
    pred = _positions(zero, np.stack([np.eye(3), Rz, Rz]))
    # AF-SfMLearner compute_re: angles of the accumulated snippet rotations, the identity entry included.
    # 3 frames: one snippet (frames 0-2): 0, 10, 10 deg -> 20/3 (a mean of the frame-to-frame steps 10, 0 would
    # give 5).
    assert snippet_ate(pred, gt)["snippet_re_deg_mean"] == pytest.approx(20 / 3)


def test_snippet_rotation_error_of_a_steady_drift():
    # GT never turns, the estimate turns beta more each frame: a snippet of m frames has accumulated angles
    # 0, beta, .., (m-1) beta, mean (m-1) beta / 2. 8 frames, length 5, start frames 0 .. 5: m = 5,5,5,5,4,3
    # -> 2,2,2,2,1.5,1 beta, mean 10.5 beta / 6 = 7 beta / 4.
    beta = 3.0
    gt = _positions(np.zeros((8, 3)))
    pred = _positions(
        np.zeros((8, 3)), Rotation.from_rotvec(np.outer(np.radians(beta * np.arange(8)), [1.0, 0, 0])).as_matrix()
    )
    assert snippet_ate(pred, gt)["snippet_re_deg_mean"] == pytest.approx(7 * beta / 4, rel=1e-12)


def _compute_re_rad(T_wc_pred, T_wc_gt, length=5):
    """AF-SfMLearner compute_re from its formula: accumulate each snippet's local poses inv(T_{k-1}) T_k from the
    identity (right-multiplied, the order that telescopes; see `pose._snippet_errors`), then average over the
    entries arctan2(||(R01-R10, R12-R21, R02-R20)||, trace(R) - 1), R = gt_k inv(pred_k); radians."""

    def accumulated(T, i):
        c, out = np.eye(4), [np.eye(3)]
        for k in range(i + 1, min(i + length, len(T))):
            c = c @ np.linalg.inv(T[k - 1]) @ T[k]
            out.append(c[:3, :3])
        return out

    res = []
    for i in range(len(T_wc_gt) - 2):  # the reference's range(num_frames - 1), num_frames = N - 1 relative poses
        errs = []
        for g, p in zip(accumulated(T_wc_gt, i), accumulated(T_wc_pred, i)):
            R = g @ np.linalg.inv(p)
            s = np.linalg.norm([R[0, 1] - R[1, 0], R[1, 2] - R[2, 1], R[0, 2] - R[2, 0]])
            errs.append(np.arctan2(s, np.trace(R) - 1))
        res.append(np.mean(errs))
    return float(np.mean(res))


def test_snippet_rotation_error_is_the_published_compute_re_in_degrees():
    gt = _trajectory(12, 3)
    pred = _noisy(gt, 4)
    expected = math.degrees(_compute_re_rad(pred, gt))
    assert expected > 1.0  # a real error, not the trivial 0
    assert snippet_ate(pred, gt)["snippet_re_deg_mean"] == pytest.approx(expected, rel=1e-10)
    assert pose_metrics(pred, gt).snippet_re_deg == pytest.approx(expected, rel=1e-10)


def _reference_snippet_loop(T_wc_pred, T_wc_gt, track_length=5):
    """The AF-SfMLearner / EndoDAC `evaluate_pose.py` loop as notes/data.md 3.3 writes it, on local (relative)
    poses: num_frames is the number of RELATIVE poses, snippets start at range(num_frames - 1), each takes
    local[i : i + track_length - 1] accumulated from an identity origin (dump_xyz), then offset, LS scale and
    sqrt(sum) / N. Returns the per-snippet ATEs."""

    def local(T):  # T_{k-1 <- k}: camera k in camera k-1, one per frame pair
        return np.array([np.linalg.inv(T[k - 1]) @ T[k] for k in range(1, len(T))])

    def dump_xyz(rel):
        c, xyzs = np.eye(4), [np.zeros(3)]
        for T in rel:
            c = c @ T
            xyzs.append(c[:3, 3].copy())
        return np.array(xyzs)

    gt_local, pred_local = local(T_wc_gt), local(T_wc_pred)
    num_frames = gt_local.shape[0]
    ates = []
    for i in range(num_frames - 1):
        xyz_gt = dump_xyz(gt_local[i : i + track_length - 1])
        xyz_pred = dump_xyz(pred_local[i : i + track_length - 1])
        offset = xyz_gt[0] - xyz_pred[0]
        pred = xyz_pred + offset[None, :]
        scale = np.sum(xyz_gt * pred) / np.sum(pred**2)
        ates.append(np.sqrt(np.sum((pred * scale - xyz_gt) ** 2)) / xyz_gt.shape[0])
    return np.array(ates)


@pytest.mark.parametrize(("frames", "track_length"), [(3, 5), (4, 5), (9, 5), (9, 3), (6, 2)])
def test_snippet_ate_is_the_reference_loop(frames, track_length):
    gt = _trajectory(frames, 20 + frames)
    pred = _sim3(_noisy(gt, 30 + frames), 0.2, Rotation.from_rotvec([0.4, -0.3, 1.0]).as_matrix(), np.ones(3))
    expected = _reference_snippet_loop(pred, gt, track_length)
    assert len(expected) == frames - 2  # N - 2 snippets, start frames 0 .. N-3
    out = snippet_ate(pred, gt, track_length)
    assert out["snippets"] == len(expected)
    assert expected.mean() > 1e-3  # a real error, not the trivial 0
    assert out["snippet_ate_mean"] == pytest.approx(expected.mean(), rel=1e-10)
    assert out["snippet_ate_std"] == pytest.approx(expected.std(), rel=1e-9)
    errors = pose_errors(pred, gt, track_length)
    np.testing.assert_allclose(errors.snippet_ate, expected, rtol=1e-10)
    assert errors.snippet_re_deg.shape == (frames - 2,) and errors.rpe_trans.shape == (frames - 1,)


def test_rotation_angle_is_the_geodesic_angle():
    # ||s|| of the skew part is 2 sin(theta) and trace - 1 is 2 cos(theta), so arctan2 gives theta in [0, 180]
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    theta = np.concatenate([rng.uniform(0, np.pi, 47), [0.0, 1e-9, np.pi - 1e-9]])
    R = Rotation.from_rotvec(axes * theta[:, None]).as_matrix()
    np.testing.assert_allclose(rotation_angle_deg(R), np.degrees(theta), atol=1e-6)
    s = np.stack([R[:, 0, 1] - R[:, 1, 0], R[:, 1, 2] - R[:, 2, 1], R[:, 0, 2] - R[:, 2, 0]], -1)
    np.testing.assert_allclose(np.linalg.norm(s, axis=-1), 2 * np.sin(theta), atol=1e-12)


def test_bad_trajectories_raise():
    gt = _trajectory(5, 0)
    with pytest.raises(ValueError, match="differ in length"):
        ate(gt[:4], gt)
    with pytest.raises(ValueError, match="delta"):
        rpe(gt, gt, delta=5)
    stuck = np.tile(np.eye(4), (5, 1, 1))  # a camera that never moves: ATE = spread of the GT about its centroid
    spread = math.sqrt(np.mean(np.sum((gt[:, :3, 3] - gt[:, :3, 3].mean(0)) ** 2, 1)))
    assert ate(stuck, gt) == pytest.approx(spread)
