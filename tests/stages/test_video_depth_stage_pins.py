"""Stage `video_depth` masks labels with the field of view: outside it they are invalid and zero, so the black
surround stays out of the labels and out of the median they are divided by."""

from __future__ import annotations

import numpy as np

from endo3r.backends.video_depth import PseudoDepth
from stages.video_depth import _masked


def test_labels_outside_the_field_of_view_are_invalid_and_zero():
    """Video Depth Anything gets no field of view (its alignment is the package's own), so the stage's mask is the
    only thing keeping its guesses for the black surround out of the labels and out of the median they are divided
    by (stage version 2)."""
    inv = np.full((2, 4, 5), 0.7, np.float32)
    lab = PseudoDepth(inv, np.ones(inv.shape, bool))
    area = np.zeros((4, 5), bool)
    area[1:3, 1:4] = True
    out = _masked(lab, area)
    np.testing.assert_array_equal(out.valid, np.broadcast_to(area, inv.shape))
    assert (out.inv_depth[:, ~area] == 0).all() and (out.inv_depth[:, area] == np.float32(0.7)).all()
