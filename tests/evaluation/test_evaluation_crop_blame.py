"""Only a crop that does not fit a sequence's frames is blamed on the crop: a cropped run that fails for another
reason (a 1-frame sequence the online loop cannot reconstruct, a frame without an image) fails the sequence with
that reason. The crop handler used to read any DataError of a cropped run as "the input crop does not fit"."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from endo3r.evaluation.evaluate import ReconstructorPredictor, SequencePrediction, evaluate_sequences
from endo3r.options import ReconstructorOptions, load_model
from endo3r.reconstruct import Reconstructor

HW = (288, 720)
"""Hamlyn-like frames: 288 rows, as EndoDAC's crop of sequences > 13 needs."""


def _hamlyn_seq(sid, n, missing=()):
    rng = np.random.default_rng(n)

    def frames():
        for k in range(n):
            image = None if k in missing else rng.integers(0, 255, (*HW, 3), dtype=np.uint8)
            yield SimpleNamespace(index=k, image=image, depth_gt=np.full(HW, 50.0, np.float32), T_wc=None)

    return SimpleNamespace(id=sid, root="/data/hamlyn", dataset="hamlyn", frames=frames)


def test_a_one_frame_sequence_fails_for_its_length_not_the_crop():
    torch.set_num_threads(1)
    model = load_model(ReconstructorOptions(model="tiny", random_init=True), "test")
    predictor = ReconstructorPredictor(Reconstructor(model, "spann3r", flow=None, fov=False))
    seqs = [_hamlyn_seq("rectified14", 1), _hamlyn_seq("rectified15", 3)]
    report = evaluate_sequences(seqs, predictor, "per_frame_median", dataset="hamlyn")
    assert list(report["failed"]) == ["rectified14"] and report["depth_failed"] == {}
    assert report["failed"]["rectified14"] == "the input frames: needs at least 2 frames to reconstruct"
    scored = report["sequences"]["rectified15"]["depth"]["per_frame_median"]
    assert scored["frames"] == 3 and scored["input_hw"] == [288, 410]


class _Flat:
    size_hw = (48, 64)

    def __call__(self, images):
        n = sum(1 for _ in images)
        return SequencePrediction(depth=np.full((n, 48, 64), 50.0), T_wc=np.tile(np.eye(4), (n, 1, 1)))


@pytest.mark.parametrize("protocol", ["all", "per_frame_median"])
def test_a_frame_without_an_image_is_not_blamed_on_the_crop(protocol):
    # with 'all' the uncropped run meets the frame first; with the cropped protocol alone the reason is the same
    seqs = [_hamlyn_seq("rectified16", 3, missing={1}), _hamlyn_seq("rectified17", 2)]
    report = evaluate_sequences(seqs, _Flat(), protocol, dataset="hamlyn")
    assert report["failed"] == {"rectified16": "/data/hamlyn: sequence 'rectified16' frame 1 has no image"}
    assert report["depth_failed"] == {} and report["sequences"]["rectified17"]["depth"]["per_frame_median"]["frames"]
