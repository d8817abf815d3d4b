"""A sequence the online loop cannot reconstruct (one frame: the network works on pairs) is that sequence's failure,
recorded under 'failed' as a broken file is; it used to raise a bare ValueError out of `evaluate_sequences` and lose
every sequence scored before it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from endo3r.data.schema import DataError
from endo3r.evaluation.evaluate import ReconstructorPredictor, evaluate_sequences
from endo3r.options import ReconstructorOptions, load_model
from endo3r.reconstruct import Reconstructor


def _seq(sid, n, hw):
    rng = np.random.default_rng(len(sid))

    def frames():
        for k in range(n):
            T = np.eye(4)
            T[:3, 3] = [k, 0.0, 0.0]
            image = rng.integers(0, 255, (*hw, 3), dtype=np.uint8)
            yield SimpleNamespace(index=k, image=image, depth_gt=np.full(hw, 50.0, np.float32), T_wc=T)

    return SimpleNamespace(id=sid, root="/data", dataset="synthetic", frames=frames)


@pytest.fixture(scope="module")
def predictor():
    torch.set_num_threads(1)
    model = load_model(ReconstructorOptions(model="tiny", random_init=True), "test")
    return ReconstructorPredictor(Reconstructor(model, "spann3r", flow=None, fov=False))


def test_a_one_frame_sequence_fails_alone(predictor):
    hw = predictor.size_hw
    rep = evaluate_sequences([_seq("one", 1, hw), _seq("four", 4, hw)], predictor, "released")
    assert set(rep["sequences"]) == {"four"} and rep["sequences"]["four"]["frames"] == 4
    assert "needs at least 2 frames" in rep["failed"]["one"]


def test_strict_stops_at_it_with_the_data_error(predictor):
    with pytest.raises(DataError, match="needs at least 2 frames"):
        evaluate_sequences([_seq("one", 1, predictor.size_hw)], predictor, "released", strict=True)


def test_gt_depth_is_resized_where_the_image_pixels_look():
    """GT depth goes to the prediction's grid by pixel centres: with a ramp along x at 4x the grid, working pixel u
    reads source column 4u + 2, half a source pixel from the INTER_AREA image's 4u + 1.5 (plain nearest read 4u,
    0.375 working px up-left of what the network saw)."""
    from endo3r.evaluation.evaluate import _stream

    h, w, s = 4, 5, 4
    ramp = np.tile(10.0 + np.arange(w * s, dtype=np.float32), (h * s, 1))
    seq = SimpleNamespace(id="ramp", root="/data", frames=lambda: iter([SimpleNamespace(
        index=0, image=np.zeros((h * s, w * s, 3), np.uint8), depth_gt=ramp, T_wc=np.eye(4))]))  # fmt: skip
    sink = {"pending": []}
    list(_stream(seq, None, (h, w), None, sink, keep_small=True, keep_full=False))
    small = sink["pending"][0].depth_small
    np.testing.assert_array_equal(small, np.tile(10.0 + s * np.arange(w) + s // 2, (h, 1)))
