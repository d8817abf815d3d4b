"""Regression tests of the data-prep backends found in review."""

import numpy as np
import pytest
from backend_scenes import make_stereo_scene

from endo3r.backends.rectify import Rectifier
from endo3r.data.schema import StereoCalibration


def test_swapped_stereo_views_are_refused():
    """X_r = R X_l + T with T_x > 0 puts the 'right' camera on the left: every disparity x_l - x_r would be negative
    and stereo depth silently empty, so the rectifier must say so."""
    c = make_stereo_scene(size=(160, 128)).calib
    ok = Rectifier(c)
    assert ok.P2[0, 3] == pytest.approx(-ok.K_rect[0, 0] * ok.baseline_mm)
    # The same rig described from the right camera's side: T of the inverse transform, views swapped.
    R_rl = c.R.T
    T_rl = -c.R.T @ np.asarray(c.T)
    swapped = StereoCalibration(c.K_right, c.dist_right, c.K_left, c.dist_left, R_rl, T_rl, c.image_size)
    with pytest.raises(ValueError, match="swapped"):
        Rectifier(swapped)
    mirrored = StereoCalibration(c.K_left, c.dist_left, c.K_right, c.dist_right, c.R, -np.asarray(c.T), c.image_size)
    with pytest.raises(ValueError, match="swapped"):
        Rectifier(mirrored)
