"""Trajectories a Sim(3) fit cannot score: too few poses, a ground-truth camera that never moves; and non-finite
ground-truth depth. Each once gave a perfect score (0) instead of a refusal."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endo3r.evaluation.evaluate import SequencePrediction, evaluate_sequences
from endo3r.evaluation.metrics import depth_metrics, median_scale
from endo3r.evaluation.pose import StillGroundTruth, align_trajectory, ate, pose_errors, rpe
from tests.evaluation.test_evaluation_pose_intervals import _PosedSequence


def _turning_in_place(n: int) -> np.ndarray:
    """GT cameras that only turn about a fixed centre."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec([[0.0, 0.05 * k, 0.0] for k in range(n)]).as_matrix()
    T[:, :3, 3] = [1.0, 2.0, 3.0]
    return T


def _wandering(n: int, seed: int = 0) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.cumsum(np.random.default_rng(seed).normal(0.0, 5.0, (n, 3)), 0)
    return T


def test_a_still_gt_camera_is_refused_under_sim3_not_scored_zero():
    gt, pred = _turning_in_place(6), _wandering(6)
    for fn in (ate, align_trajectory, pose_errors):
        with pytest.raises(ValueError, match="never moves"):
            fn(pred, gt)
    with pytest.raises(ValueError, match="never moves"):
        rpe(pred, gt)


def test_a_still_gt_camera_keeps_its_se3_ate():
    # SE(3) only moves the estimate rigidly: its ATE is the estimate's own spread about its centroid
    gt, pred = _turning_in_place(6), _wandering(6)
    centres = pred[:, :3, 3]
    spread = np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, axis=1)))
    assert ate(pred, gt, with_scale=False) == pytest.approx(spread, rel=1e-9)


def test_rounding_jitter_counts_as_still_but_a_real_motion_does_not():
    gt = _turning_in_place(6)
    gt[:, :3, 3] += np.random.default_rng(1).normal(0.0, 1e-15, (6, 3))
    with pytest.raises(ValueError, match="never moves"):
        ate(_wandering(6), gt)
    gt[:, 0, 3] += 0.01 * np.arange(6)  # 0.01 mm per frame: small, but a trajectory
    assert ate(gt, gt) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("pred_moves", [False, True])
def test_fewer_than_three_poses_always_raise(n, pred_moves):
    gt = _wandering(n, seed=3)
    pred = gt.copy() if pred_moves else np.tile(np.eye(4), (n, 1, 1))
    with pytest.raises(ValueError, match=">= 3 poses"):
        ate(pred, gt)


def test_inf_gt_depth_is_unknown_like_nan():
    gt = np.full((4, 4), 10.0)
    pred = np.full((4, 4), 11.0)
    gt[0, 0], pred[0, 0] = np.inf, 5.0  # the pixel would be AbsRel NaN and RMSE inf if scored
    m = depth_metrics(pred, gt)
    assert m["abs_rel"] == pytest.approx(0.1) and m["rmse"] == pytest.approx(1.0) and m["delta1"] == 1.0
    assert median_scale(pred, gt) == pytest.approx(10.0 / 11.0)


class _Wanderer:
    size_hw = (8, 10)
    input_fit = "resize"

    def __call__(self, images) -> SequencePrediction:
        n = sum(1 for _ in images)
        return SequencePrediction(depth=np.full((n, 8, 10), 0.5), T_wc=_wandering(n))


def test_evaluate_records_a_still_gt_camera_as_a_pose_failure_and_still_scores_depth():
    report = evaluate_sequences(
        [_PosedSequence("still", _turning_in_place(6))], _Wanderer(), "released", dataset="synthetic"
    )
    seq = report["sequences"]["still"]
    assert seq["pose"] is None and "never moves" in report["pose_gt_failed"]["still"]
    assert seq["pose_error"] is None and report["pose_failed"] == {}  # the GT's failure, not the method's
    assert seq["depth"]["released"]["metrics"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)


def test_a_still_gt_camera_is_its_own_error_class():
    with pytest.raises(StillGroundTruth, match="never moves"):
        pose_errors(_wandering(6), _turning_in_place(6))


def test_another_pose_value_error_is_not_blamed_on_the_gt():
    """Every ValueError of pose_errors was recorded as the GT's failure ('pose_gt_failed'): a snippet length of 1
    through the API, a mistake of the call, read as "a GT camera that never moves" and the run went on."""
    with pytest.raises(ValueError, match="track_length 1") as caught:
        evaluate_sequences(
            [_PosedSequence("moving", _wandering(6))], _Wanderer(), "released", dataset="synthetic", snippet_length=1
        )
    assert not isinstance(caught.value, StillGroundTruth)
