"""Depth protocols against hand-computed values (endo3r.evaluation.protocols / metrics)."""

import math

import numpy as np
import pytest

from endo3r.evaluation.metrics import depth_metrics, median_scale
from endo3r.evaluation.protocols import (
    DepthProtocol,
    combine_sequences,
    evaluate_depth,
    evaluate_sequence,
    get_protocol,
)

RNG = np.random.default_rng(0)


def _gt(n=3, shape=(8, 10)):
    return [RNG.uniform(20.0, 120.0, shape) for _ in range(n)]


def _quarter_pattern(shape=(8, 10), depth=50.0, factor=1.5):
    """GT constant `depth`; prediction = GT except a quarter of the pixels, which are `factor` times too far."""
    gt = np.full(shape, depth)
    pred = gt.copy()
    pred.flat[: gt.size // 4] *= factor
    return pred, gt


@pytest.mark.parametrize("name", ["released", "per_frame_median", "scale_shift_disparity"])
def test_constant_scale_gives_zero_error(name):
    gt = _gt()
    res = evaluate_sequence([g * 3.7 for g in gt], gt, name)
    assert res.frames == 3
    assert res.metrics["abs_rel"] < 1e-12 and res.metrics["rmse"] < 1e-9
    assert res.metrics["delta1"] == 1.0


@pytest.mark.parametrize("name", ["released", "per_frame_median"])
def test_known_multiplicative_pattern(name):
    # median(pred) = 50 = median(gt): the median scale is exactly 1 after any global rescale of the prediction
    pred, gt = _quarter_pattern()
    res = evaluate_sequence([pred * 0.01], [gt], name)
    m = res.metrics
    assert math.isclose(res.scales[0] * 0.01, 1.0, rel_tol=1e-12)
    assert math.isclose(m["abs_rel"], 0.25 * 0.5, rel_tol=1e-9)
    assert math.isclose(m["sq_rel"], 0.25 * 25.0**2 / 50.0, rel_tol=1e-9)
    assert math.isclose(m["rmse"], math.sqrt(0.25 * 25.0**2), rel_tol=1e-9)
    assert math.isclose(m["rmse_log"], math.sqrt(0.25) * math.log(1.5), rel_tol=1e-9)
    assert m["delta1"] == pytest.approx(0.75) and m["delta2"] == 1.0 and m["delta3"] == 1.0


def test_released_uses_one_scale_per_sequence():
    gt = [np.full((4, 4), 50.0)] * 2
    preds = [gt[0] * 2.0, gt[1] * 4.0]
    # concatenated prediction median = (100 + 200) / 2 = 150 -> scale 1/3 -> frames 33.3 and 66.7 -> AbsRel 1/3 each
    released = evaluate_sequence(preds, gt, "released")
    assert released.scales == [pytest.approx(1 / 3)]
    assert released.metrics["abs_rel"] == pytest.approx(1 / 3)
    per_frame = evaluate_sequence(preds, gt, "per_frame_median")
    assert per_frame.scales == [pytest.approx(0.5), pytest.approx(0.25)]
    assert per_frame.metrics["abs_rel"] < 1e-12


def test_caps_mask_gt_and_clamp_prediction():
    proto = get_protocol("per_frame_median")
    assert proto.caps_mm == (1e-3, 150.0)
    assert get_protocol("per_frame_median", dataset="c3vd").max_depth == 100.0
    gt = np.full((4, 5), 100.0)
    pred = gt.copy()
    pred[0, 0] = 1000.0  # clamped to 150 -> relative error 0.5 on 1 of 20 pixels
    gt_out = gt.copy()
    gt_out[1, 1] = 200.0  # beyond the cap: ignored even though the prediction is far off there
    pred[1, 1] = 5.0
    res = evaluate_sequence([pred], [gt_out], proto)
    assert res.metrics["abs_rel"] == pytest.approx(0.5 / 19)
    # released: caps are metres by default (inactive for mm-range depth); cap_unit_mm=1 makes them mm
    released = evaluate_sequence([pred], [gt_out], "released")
    assert get_protocol("released").caps_mm == pytest.approx((0.1, 1e5))
    mm_caps = evaluate_sequence([pred], [gt_out], get_protocol("released", overrides={"cap_unit_mm": 1.0}))
    assert mm_caps.frames == 0 and math.isnan(mm_caps.metrics["abs_rel"])  # all GT (>= 100 mm) is outside (1e-4, 100)
    # metres caps: nothing masked or clamped; median scale 1; errors 900/100 and 195/200 on 2 of 20 pixels
    assert released.frames == 1 and released.metrics["abs_rel"] == pytest.approx((9.0 + 0.975) / 20)


def test_frame_weighting_across_unequal_sequences():
    pred, gt = _quarter_pattern()
    seq_a = ([pred], [gt])  # 1 frame, AbsRel 0.125
    exact = _gt(3)
    seq_b = ([g * 2 for g in exact], exact)  # 3 frames, AbsRel 0
    per_seq, overall = evaluate_depth({"a": seq_a, "b": seq_b}, "released")
    assert per_seq["a"].frames == 1 and per_seq["b"].frames == 3
    assert overall["abs_rel"] == pytest.approx(0.125 / 4)  # not the mean of sequences (0.0625)
    assert overall["frames"] == 4 and overall["sequences"] == 2
    assert combine_sequences([per_seq["b"], per_seq["a"]])["abs_rel"] == pytest.approx(0.125 / 4)


def test_frames_without_valid_gt_are_dropped():
    gt = _gt(2)
    empty = np.zeros_like(gt[0])
    res = evaluate_sequence([gt[0], gt[1], gt[0]], [gt[0], gt[1], empty], "per_frame_median")
    assert res.frames == 2 and len(res.per_frame) == 2


def test_scale_shift_disparity_recovers_affine_disparity():
    gt = _gt(4)
    s, t = 0.37, 0.004  # pred disparity = (gt disparity - t) / s
    preds = [1.0 / ((1.0 / g - t) / s) for g in gt]
    res = evaluate_sequence(preds, gt, "scale_shift_disparity")
    assert res.scales[0] == pytest.approx(s, rel=1e-9) and res.shift == pytest.approx(t, rel=1e-9)
    assert res.metrics["abs_rel"] < 1e-10
    # median scaling cannot undo a shift in disparity
    assert evaluate_sequence(preds, gt, "released").metrics["abs_rel"] > 1e-3


def test_released_resizes_both_maps_to_320x256_nearest():
    """Prediction and GT of different sizes, patterns of whole columns, so only resizing both to one grid can score
    them, and the value is that of the 256x320 grid (nearest: 8x and 4x column repeats)."""
    gt = np.full((64, 80), 100.0)
    gt[:, :31] = 50.0  # x4 -> columns 0..123 at 50 mm, 124..319 at 100 mm
    pred = np.full((32, 40), 50.0)
    pred[:, :10] = 25.0  # x8 -> columns 0..79 at 25, 80..319 at 50
    # On 256x320: median GT 100 (196 of 320 columns), median prediction 50 (240 of 320): scale 2, so the prediction
    # is 50 on columns 0..79 and 100 on 80..319. Columns 80..123 (44 of 320) have GT 50 and prediction 100 (ratio
    # 2), every other pixel is exact: AbsRel 44/320 = 0.1375, SqRel 0.1375 * 50^2 / 50, RMSE sqrt(0.1375 * 50^2),
    # RMSE log ln 2 sqrt(0.1375), delta < 1.25^k 1 - 0.1375 for k = 1..3 (2 > 1.25^3). Scored at the prediction's
    # 32x40 instead (GT nearest-downsampled: columns 0..15 at 50) it would be 6/40 = 0.15; a bilinear resize would
    # blend the GT's step; and without any resize the two sizes cannot be compared at all.
    frac = 44 / 320
    res = evaluate_sequence([pred], [gt], "released")
    assert res.metrics["abs_rel"] == pytest.approx(frac, rel=1e-12)
    assert res.metrics["sq_rel"] == pytest.approx(frac * 50.0, rel=1e-12)
    assert res.metrics["rmse"] == pytest.approx(math.sqrt(frac * 2500.0), rel=1e-12)
    assert res.metrics["rmse_log"] == pytest.approx(math.log(2.0) * math.sqrt(frac), rel=1e-12)
    for k in (1, 2, 3):
        assert res.metrics[f"delta{k}"] == pytest.approx(1.0 - frac, rel=1e-12)
    assert res.scales == pytest.approx([2.0])  # the one median ratio of the sequence
    # a protocol scored on the prediction's grid refuses maps of different sizes (per_frame_median scores at the
    # GT's resolution instead: tests/evaluation/test_evaluation_endodac.py)
    on_pred_grid = get_protocol("per_frame_median", overrides={"score_at": "prediction"})
    with pytest.raises(ValueError, match="must be equal"):
        evaluate_sequence([pred], [gt[:10]], on_pred_grid)


def test_bad_protocol_names_and_fields():
    with pytest.raises(ValueError, match="unknown depth protocol"):
        get_protocol("median")
    with pytest.raises(ValueError, match="unknown field"):
        get_protocol("released", overrides={"max_dpeth": 3})
    with pytest.raises(ValueError, match="alignment"):
        DepthProtocol("x", "mean", 0.0, 1.0)


def test_metrics_helpers():
    pred, gt = _quarter_pattern()
    assert depth_metrics(pred, gt)["abs_rel"] == pytest.approx(0.125)
    assert median_scale(pred * 4, gt) == pytest.approx(0.25)
    assert all(math.isnan(v) for v in depth_metrics(pred, np.zeros_like(gt)).values())


def test_median_ratio_uses_every_valid_pixel_even_non_positive_predictions():
    # reference protocols take median(gt[mask]) / median(pred[mask]) over the GT-defined mask; a prediction <= 0
    # still counts (then the clamp sends it to the lower cap); dropping it would move the GT median (40 vs 20)
    gt = np.array([[10.0, 20.0, 60.0]])
    pred = np.array([[-5.0, 20.0, 30.0]])
    res = evaluate_sequence([pred], [gt], "per_frame_median")
    assert res.scales == [pytest.approx(1.0)]
    lo = get_protocol("per_frame_median").min_depth
    assert res.metrics["abs_rel"] == pytest.approx(((10.0 - lo) / 10.0 + 0.0 + 30.0 / 60.0) / 3)
    released = evaluate_sequence([pred], [gt], get_protocol("released", overrides={"size_hw": None}))
    assert released.scales == [pytest.approx(1.0)]


def test_predictions_without_depth_are_counted_not_hidden():
    gt = [np.full((4, 5), 50.0), np.full((4, 5), 80.0), np.zeros((4, 5))]
    partial = gt[0] * 2.0
    partial[0, :] = np.nan  # 5 of 20 pixels have no prediction (e.g. outside the estimated field of view)
    preds = [partial, np.full((4, 5), np.nan), gt[0]]  # frame 1: no depth at all; frame 2: no GT
    res = evaluate_sequence(preds, gt, "per_frame_median")
    # frame 1 has GT but nothing to score: it must not vanish silently
    assert res.gt_frames == 2 and res.frames == 1
    assert res.gt_pixels == 40 and res.scored_pixels == 15
    assert res.coverage == pytest.approx(15 / 40)
    assert res.metrics["abs_rel"] < 1e-12  # what was predicted is exact after the median scale
    overall = combine_sequences([res, evaluate_sequence([gt[0]], [gt[0]], "per_frame_median")])
    assert overall["frames"] == 2 and overall["gt_frames"] == 3
    assert overall["coverage"] == pytest.approx((15 + 20) / (40 + 20))


def test_a_zero_lower_cap_is_refused():
    # the lower cap is where a prediction <= 0 is clamped to be scored; at 0 it would drop out of the metrics instead
    with pytest.raises(ValueError, match="min_depth"):
        get_protocol("per_frame_median", overrides={"min_depth": 0.0})
