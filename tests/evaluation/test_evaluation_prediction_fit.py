"""The GT of the protocols scored on the prediction's grid is brought there the way the predictor brought its input
(`Predictor.input_fit`): a predictor that resizes the whole frame (EndoDAC's loader stretches it) is scored
against the whole GT resized, not against its centre crop. It used to be centre-cropped for every predictor, so an
exact prediction of a frame of another aspect scored AbsRel > 0."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from endo3r.backends.rectify import DEPTH_NEAREST
from endo3r.data.schema import Frame, Sequence
from endo3r.evaluation.evaluate import SequencePrediction, evaluate_sequences
from endo3r.evaluation.protocols import FrameAccumulator, gt_window

H, W = 6, 12
"""The frames: twice as wide as the prediction's square grid."""


class _Ramp(Sequence):
    """Depth rising column by column (10 .. 21 mm); the image holds the same ramp, so a predictor can read it."""

    def __init__(self):
        super().__init__(dataset="synthetic", id="ramp", root=Path("/nonexistent/ramp"))

    def __len__(self) -> int:
        return 3

    def _iter_frames(self):
        depth = np.tile(10.0 + np.arange(W, dtype=np.float32), (H, 1))
        image = np.repeat(depth.astype(np.uint8)[..., None], 3, axis=2)
        for k in range(3):
            yield Frame(index=k, image=image, depth_gt=depth)


class _Stretching:
    """Exact depth of the whole frame, stretched to 6 x 6 (no crop), as its `input_fit` says."""

    size_hw = (6, 6)
    input_fit = "resize"

    def __call__(self, images) -> SequencePrediction:
        depth = [cv2.resize(im[..., 0].astype(np.float32), (6, 6), interpolation=DEPTH_NEAREST) for im in images]
        return SequencePrediction(depth=np.stack(depth), T_wc=np.tile(np.eye(4), (len(depth), 1, 1)))


@pytest.mark.parametrize("protocol", ["released", "scale_shift_disparity", "per_frame_median"])
def test_a_stretching_predictor_is_scored_against_the_whole_gt(protocol):
    report = evaluate_sequences([_Ramp()], _Stretching(), protocol, dataset="synthetic")
    metrics = report["overall"]["depth"][protocol]
    assert metrics["frames"] == 3 and metrics["coverage"] == 1.0
    if protocol != "per_frame_median":  # that one scores at the GT's grid: the bilinear upsampling is not exact
        assert metrics["abs_rel"] == pytest.approx(0.0, abs=1e-9) and metrics["delta1"] == 1.0


def test_an_unknown_input_fit_is_named():
    class _Squeezing(_Stretching):
        input_fit = "squeeze"

    with pytest.raises(ValueError, match=r"input_fit: expected one of \('centre_crop', 'resize'\), got 'squeeze'"):
        evaluate_sequences([_Ramp()], _Squeezing(), "released", dataset="synthetic")


def test_gt_window_and_frame_accumulator_name_an_unknown_fit():
    # one check for every caller: each names itself and lists the fits it knows
    expected = r": fit: expected one of \('centre_crop', 'resize'\), got 'squeeze'"
    with pytest.raises(ValueError, match=r"^gt_window" + expected):
        gt_window((6, 12), (6, 6), "squeeze")
    with pytest.raises(ValueError, match=r"^FrameAccumulator\(per_frame_median\)" + expected):
        FrameAccumulator("per_frame_median", "squeeze")
    assert gt_window((6, 12), (6, 6), "resize") == (0, 6, 0, 12)
