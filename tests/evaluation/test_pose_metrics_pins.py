"""Pins of the trajectory and interval metrics' edges (endo3r.evaluation.pose / metrics): bad trajectories, the
SE(3) variants, sequences that are degenerate (a camera that never moves, errors that are all 0, one snippet), and
the argument checks of the Student-t helpers. The depth-metric edges are in test_evaluation_core_pins.py."""

import copy
import json
import math

import numpy as np
import pytest

from endo3r.evaluation.metrics import (
    ate_rmse,
    depth_metrics,
    median_scale,
    metric_intervals,
    regularized_incomplete_beta,
    student_t_ppf,
    student_t_sf,
    t_interval,
    t_interval_from_moments,
)
from endo3r.evaluation.pose import (
    POSE_METRICS,
    ate,
    evo_rpe,
    pool_pose_intervals,
    pose_errors,
    pose_metrics,
    rpe,
    snippet_ate,
)
from tests.evaluation.test_evaluation_pose import _trajectory
from tests.evaluation.test_evaluation_pose_intervals import RPE_T_HALF, T_975_4, _known_pair

# ------------------------------------------------------------------------------------------------ trajectories


def test_non_finite_or_misshapen_trajectories_raise():
    gt = _trajectory(5, 0)
    lost = gt.copy()
    lost[2, 0, 3] = np.nan  # one lost pose in the estimate only: it must not be scored as if it were a number
    with pytest.raises(ValueError, match="non-finite"):
        ate(lost, gt)
    with pytest.raises(ValueError, match="non-finite"):
        pose_metrics(gt, lost)
    with pytest.raises(ValueError, match=r"must be \(N, 4, 4\)"):
        ate(gt, gt[:, :3, :])  # a 3x4 ground truth
    with pytest.raises(ValueError, match=r"must be \(N, 4, 4\)"):
        rpe(gt[:, :3, :], gt)


def test_rpe_refuses_a_zero_frame_distance():
    # delta 0 would compare every pose with itself and report a perfect RPE for any estimate
    gt = _trajectory(5, 0)
    with pytest.raises(ValueError, match=r"delta must be in 1\.\.4"):
        rpe(_trajectory(5, 1), gt, delta=0)


def test_se3_rpe_of_a_twice_too_long_trajectory_is_the_gt_step_length():
    """Right rotations, every step twice too long: RPE does not depend on a rigid alignment, so under SE(3) (or no
    alignment) a pair's translation error is exactly its GT step length; Sim(3) removes the factor 2."""
    gt = _trajectory(10, 5)
    pred = gt.copy()
    pred[:, :3, 3] *= 2.0
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=-1)
    for out in (rpe(pred, gt, with_scale=False), rpe(pred, gt, align=False)):
        assert out["rpe_trans_rmse"] == pytest.approx(math.sqrt(np.mean(steps**2)), rel=1e-9)
        assert out["rpe_trans_mean"] == pytest.approx(np.mean(steps), rel=1e-9)
        assert out["rpe_rot_deg_rmse"] == pytest.approx(0.0, abs=1e-6)
        assert out["rpe_rot_deg_mean"] == pytest.approx(0.0, abs=1e-6)
    assert evo_rpe(pred, gt, with_scale=False)["rpe_trans_rmse"] == pytest.approx(math.sqrt(np.mean(steps**2)))
    assert rpe(pred, gt)["rpe_trans_rmse"] < 1e-9


def test_ate_rmse_passes_the_scale_choice_on():
    # a copy shrunk to half about the origin: Sim(3) undoes it, SE(3) leaves half the GT's spread about its centroid
    gt = _trajectory(12, 2)
    pred = gt.copy()
    pred[:, :3, 3] *= 0.5
    centred = gt[:, :3, 3] - gt[:, :3, 3].mean(0)
    spread = math.sqrt(np.mean(np.sum(centred**2, axis=1)))
    assert ate_rmse(pred, gt) < 1e-9
    assert ate_rmse(pred, gt, with_scale=False) == pytest.approx(0.5 * spread, rel=1e-9)


def test_a_camera_that_never_moves_scores_the_gt_path():
    """A stationary estimate: Sim(3) collapses it onto the GT centroid, so the per-frame ATE residuals are the GT
    centres' distances to their centroid and the ATE is their RMSE; a snippet has nothing to scale (factor 0), so
    its error is the GT's own path from its first frame, sqrt(sum |t_j - t_i|^2) / n."""
    gt = _trajectory(7, 1)
    stuck = np.tile(np.eye(4), (7, 1, 1))
    errors = pose_errors(stuck, gt)
    dist = np.linalg.norm(gt[:, :3, 3] - gt[:, :3, 3].mean(0), axis=1)
    np.testing.assert_allclose(errors.ate_residual, dist, rtol=1e-12)
    assert errors.metrics().ate == pytest.approx(math.sqrt(np.mean(dist**2)), rel=1e-12)  # RMSE, not mean distance
    t = gt[:, :3, 3]
    expected = [np.sqrt(np.sum((t[i : i + 5] - t[i]) ** 2)) / len(t[i : i + 5]) for i in range(5)]
    np.testing.assert_allclose(errors.snippet_ate, expected, rtol=1e-12)
    assert snippet_ate(stuck, gt)["snippet_ate_mean"] == pytest.approx(np.mean(expected), rel=1e-12)


def test_sequence_snippet_std_is_the_population_std():
    # the published protocol prints np.std over snippets (ddof 0): 0.3, 0.4, 0, 0.14 have squared deviations 0.0932
    pred, gt = _known_pair()
    m = pose_metrics(pred, gt, track_length=2)
    assert m.snippet_ate_std == pytest.approx(math.sqrt(0.0932 / 4), rel=1e-9)
    assert m.snippet_ate_std == pytest.approx(snippet_ate(pred, gt, track_length=2)["snippet_ate_std"], rel=1e-12)


# ------------------------------------------------------------------------------------------------ pose intervals


def test_a_three_frame_sequence_with_one_snippet_joins_the_pool():
    # one snippet has no spread of its own (no interval), but its value still belongs to the pooled sample
    pred, gt = _known_pair()
    long, three = pose_errors(pred, gt, track_length=2), pose_errors(pred[:3], gt[:3], track_length=2)
    rec = three.intervals()
    assert rec["samples"]["snippet_ate"]["n"] == 1 and rec["metrics"]["snippet_ate"] is None
    assert t_interval_from_moments(1, 0.3, 0.0) is None
    pooled = pool_pose_intervals([long.intervals(), rec], dict.fromkeys(POSE_METRICS, 0.2))
    joint = t_interval(np.concatenate([long.snippet_ate, three.snippet_ate]))
    assert pooled["samples"]["snippet_ate"]["n"] == 5
    assert pooled["metrics"]["snippet_ate"]["half_width"] == pytest.approx(joint.half_width, rel=1e-9)


def test_a_non_finite_printed_value_gets_no_interval():
    pred, gt = _known_pair()
    means = {**dict.fromkeys(POSE_METRICS, 0.2), "snippet_ate": float("nan")}
    rec = pose_errors(pred, gt, track_length=2).intervals(means)
    assert rec["metrics"]["snippet_ate"] is None and "snippet_ate:" in rec["reason"]
    assert rec["metrics"]["snippet_re_deg"]["half_width"] > 0
    json.dumps(rec, allow_nan=False)  # the record stays strict JSON


def test_a_record_missing_some_samples_is_refused():
    pred, gt = _known_pair()
    rec = copy.deepcopy(pose_errors(pred, gt, track_length=2).intervals())
    del rec["samples"]["rpe_rot_deg"]
    with pytest.raises(ValueError, match="record 0 has no 'samples'"):
        pool_pose_intervals([rec], dict.fromkeys(POSE_METRICS, 0.2))


def test_a_zero_weight_sequence_needs_no_variance():
    """A one-pair sequence that does not count in the printed RPE (weight 0) neither voids nor changes the
    interval: it is that of the other sequence's RMSE alone (t at its n - 1 = 4 degrees of freedom)."""
    pred, gt = _known_pair()
    rec = pose_errors(pred, gt, track_length=2).intervals()
    short = copy.deepcopy(rec)
    short["samples"]["rpe_trans"] = {**short["samples"]["rpe_trans"], "n": 1, "std": 0.0}
    out = pool_pose_intervals([rec, short], dict.fromkeys(POSE_METRICS, 1.0), weights=[6, 0])
    entry = out["metrics"]["rpe_trans"]
    assert entry["half_width"] == pytest.approx(RPE_T_HALF, rel=1e-9)
    assert entry["df"] == pytest.approx(4.0, rel=1e-12) and entry["t"] == pytest.approx(T_975_4, rel=1e-9)


# ------------------------------------------------------------------------------------------------- depth metrics


def test_depth_metrics_refuse_maps_of_different_shapes():
    # (1, 3) against (2, 3) would broadcast silently and score one prediction row against two GT rows
    with pytest.raises(ValueError, match="same shape"):
        depth_metrics(np.ones((1, 3)), np.ones((2, 3)))


def test_delta3_counts_ratios_below_1_25_cubed():
    # 1.25^3 = 1.953125: a ratio of 1.9 is accurate at delta3 only, 2.0 at none
    m = depth_metrics(np.array([1.9, 2.0, 1.0]), np.ones(3))
    assert (m["delta1"], m["delta2"], m["delta3"]) == pytest.approx((1 / 3, 1 / 3, 2 / 3), rel=1e-12)


def test_median_scale_is_the_ratio_of_the_medians():
    # median(gt) / median(pred) = 4 / 2; the median of the per-pixel ratios (1, 2, 0.5) would be 1
    assert median_scale(np.array([1.0, 2.0, 10.0]), np.array([1.0, 4.0, 5.0])) == 2.0


def test_median_scale_without_a_common_pixel_raises():
    with pytest.raises(ValueError, match="no pixel is valid"):
        median_scale(np.array([1.0, np.nan, -2.0]), np.array([0.0, 3.0, 4.0]))


# ------------------------------------------------------------------------------------------- Student-t helpers


def test_student_t_helpers_refuse_arguments_outside_their_domain():
    with pytest.raises(ValueError, match="a, b > 0"):
        regularized_incomplete_beta(0.0, 1.0, 0.5)
    with pytest.raises(ValueError, match="0 <= x <= 1"):
        regularized_incomplete_beta(1.0, 1.0, 1.5)
    with pytest.raises(ValueError, match="df > 0"):
        student_t_sf(1.0, 0.0)
    with pytest.raises(ValueError, match="0 < q < 1"):
        student_t_ppf(0.0, 3)
    with pytest.raises(ValueError, match="df > 0"):
        student_t_ppf(0.975, 0)
    with pytest.raises(ValueError, match="level"):
        t_interval_from_moments(5, 0.1, 0.01, level=0.0)
    with pytest.raises(ValueError, match="std must be >= 0"):
        t_interval_from_moments(5, 0.1, -0.01)


def test_student_t_tail_below_zero():
    # df = 1 is the Cauchy distribution: P(T > t) = 1/2 - atan(t) / pi, so P(T > -1) = 3/4
    assert student_t_sf(-1.0, 1.0) == pytest.approx(0.75, rel=1e-12)
    assert student_t_sf(1.0, 1.0) == pytest.approx(0.25, rel=1e-12)


def test_an_undefined_spread_gives_no_interval():
    assert t_interval_from_moments(5, 0.1, float("nan")) is None


def test_metric_intervals_centre_on_the_printed_means_at_the_requested_level():
    # values 1 and 3 (sem 1) centred on a printed 2.5; at level 0.5 the t quantile is t_{0.75, 1} = tan(pi / 4) = 1
    rec = metric_intervals([{"a": 1.0}, {"a": 3.0}], ("a",), means={"a": 2.5}, level=0.5)
    assert rec["t"] == pytest.approx(1.0, rel=1e-12)
    assert rec["metrics"]["a"] == pytest.approx({"half_width": 1.0, "lo": 1.5, "hi": 3.5}, rel=1e-12)


def test_a_metric_without_a_known_range_keeps_its_symmetric_interval():
    # a signed quantity (e.g. a bias) may be negative: only the depth metrics' own ranges clip lo / hi
    rec = metric_intervals([{"bias": -1.0}, {"bias": 1.0}], ("bias",))
    half = math.tan(0.475 * math.pi)  # t_{0.975, 1}, sem 1
    assert rec["metrics"]["bias"] == pytest.approx({"half_width": half, "lo": -half, "hi": half}, rel=1e-12)
