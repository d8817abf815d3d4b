"""Depth Anything V2 labels after the frame-to-frame alignment: a pixel the scale and shift push to zero or below is
no inverse depth and comes back invalid with value 0 (the PseudoDepth contract), never a negative label to fit."""

from __future__ import annotations

import numpy as np

from endo3r.backends.video_depth import make_video_depth_backend


def test_aligned_labels_that_fall_to_zero_or_below_are_invalid(tmp_path, save_tiny_depth_anything):
    """A frame's least-squares scale and shift onto its window can push pixels that had no partner in the window
    (invalid there, valid here) to <= 0: such pixels are no inverse depth and must come back invalid with value 0
    (the PseudoDepth contract), not as a negative label that the depth loss fits."""
    path = tmp_path / "tiny"
    save_tiny_depth_anything(path, image_size=56)
    be = make_video_depth_backend("depth_anything_v2", model=str(path), input_size=56, batch_size=2, align_window=4)
    ramp = np.linspace(1.0, 2.0, 48 * 64, dtype=np.float32).reshape(48, 64)
    f0 = ramp.copy()
    f0[0, 0] = 0.0  # invalid in frame 0
    f1 = ramp + 10.0  # frame 1 = frame 0 + 10: fit scale 1, shift -10, correlation 1
    f1[0, 0] = 5.0  # valid in frame 1, aligned to 5 - 10 = -5
    be.predict_frames = lambda frames: np.stack([f0, f1])[: len(frames)]
    lab = be(np.zeros((2, 48, 64, 3), np.uint8))
    np.testing.assert_allclose(lab.inv_depth[1][1:], ramp[1:], atol=1e-4)  # the alignment did what is assumed
    assert not lab.valid[1, 0, 0] and lab.inv_depth[1, 0, 0] == 0.0
    assert (lab.inv_depth[lab.valid] > 0).all()
