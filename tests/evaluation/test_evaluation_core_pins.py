"""Pins of the depth metrics' edge rules: the strict `<` of delta < 1.25^k, and which pixels `depth_metrics` and
`median_scale` leave out (unknown GT, and a prediction that is not finite or not in front of the camera)."""

import math

import numpy as np

from endo3r.evaluation.metrics import depth_metrics, median_scale


def test_delta_accuracy_is_strictly_below_the_threshold():
    # 5 / 4 == 1.25 exactly (quantised depth can hit it): Monodepth2's `<` does not count it as accurate
    assert depth_metrics(np.array([5.0, 1.0]), np.array([4.0, 1.0]))["delta1"] == 0.5
    assert depth_metrics(np.array([5.0, 1.0]), np.array([4.0, 1.0]))["delta2"] == 1.0


def test_depth_metrics_leave_out_predictions_not_in_front_of_the_camera():
    gt = np.array([2.0, 4.0, 5.0, 8.0, 3.0])
    pred = np.array([2.0, 4.0, 4.5, 0.0, -1.5])  # the last two are no depth at all
    m = depth_metrics(pred, gt)
    # only the first three pixels count: relative errors 0, 0, 1/10
    assert math.isclose(m["abs_rel"], 0.1 / 3.0, rel_tol=1e-12)
    assert math.isclose(m["rmse"], math.sqrt(0.25 / 3.0), rel_tol=1e-12)
    assert math.isclose(m["rmse_log"], abs(math.log(0.9)) / math.sqrt(3.0), rel_tol=1e-12)
    assert math.isclose(m["delta1"], 1.0)


def test_median_scale_uses_the_pixels_valid_in_both_maps():
    gt = np.array([2.0, 4.0, 6.0, 0.0, 0.0, 10.0, 12.0])  # two unknown GT pixels
    pred = np.array([1.0, 2.0, 3.0, 9.0, 9.0, np.nan, -4.0])  # a NaN and a negative prediction where GT is known
    # left: gt 2, 4, 6 and pred 1, 2, 3 -> median(gt) / median(pred) = 4 / 2
    assert median_scale(pred, gt) == 2.0


def test_median_scaled_evaluation_of_a_prediction_right_up_to_scale_is_perfect():
    """The demo's scoring (median scale, then the metrics) of a depth map equal to GT / 3 wherever it is a depth,
    with points behind the camera, NaNs and unknown GT mixed in: every metric is that of a perfect prediction."""
    rng = np.random.default_rng(0)
    gt = rng.uniform(20.0, 80.0, (12, 16))
    gt[:2] = 0.0  # no GT in the top rows
    pred = gt / 3.0
    pred[5, :6] = -rng.uniform(1.0, 30.0, 6)  # behind the camera
    pred[7, 3:8] = 0.0
    pred[9, 10:] = np.nan
    pred[:2] = rng.uniform(1.0, 500.0, (2, 16))  # anything where GT is unknown
    scale = median_scale(pred, gt)
    assert math.isclose(scale, 3.0, rel_tol=1e-12)
    m = depth_metrics(pred * scale, gt)
    for name in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert m[name] < 1e-12, name
    assert m["delta1"] == m["delta2"] == m["delta3"] == 1.0
