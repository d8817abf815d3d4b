"""Depth protocol edge cases the benchmarks define: valid GT lies strictly between the caps (a pixel at the lower
cap is not scored), a median prediction <= 0 has no alignment (scale NaN, not a negative scale), and
scale_shift_disparity floors the prediction to the lower cap before inverting it, so a pixel of depth 0 scores like
one at the cap instead of breaking the fit."""

from __future__ import annotations

import dataclasses

import numpy as np

from endo3r.evaluation.protocols import PROTOCOLS, evaluate_sequence


def test_gt_exactly_at_the_lower_cap_is_not_valid():  # valid GT is min < gt < max, strictly
    proto = dataclasses.replace(PROTOCOLS["scale_shift_disparity"], alignment="none", min_depth=10.0, max_depth=150.0)
    gt = np.array([[10.0, 20.0], [30.0, 40.0]])
    res = evaluate_sequence([gt.copy()], [gt], proto)
    assert res.gt_pixels == 3 and res.scored_pixels == 3


def test_a_negative_median_prediction_has_no_alignment():  # NaN when median(pred) <= 0
    gt = np.full((2, 2), 50.0)
    res = evaluate_sequence([-np.ones((2, 2))], [gt], dataclasses.replace(PROTOCOLS["released"], size_hw=None))
    assert len(res.scales) == 1 and np.isnan(res.scales[0])


def test_scale_shift_floors_the_prediction_before_inverting_it():
    proto = PROTOCOLS["scale_shift_disparity"]
    lo = proto.caps_mm[0]
    rng = np.random.default_rng(0)
    gt = rng.uniform(20, 100, (4, 4))
    pred = gt.copy()
    pred[0, 0] = 0.0  # a pixel the network gave no depth (0), floored to the lower cap like the benchmark
    floored = pred.copy()
    floored[0, 0] = lo
    a, b = evaluate_sequence([pred], [gt], proto), evaluate_sequence([floored], [gt], proto)
    assert np.isfinite(a.scales[0]) and np.isfinite(a.shift)
    assert a.metrics == b.metrics and a.scales == b.scales
