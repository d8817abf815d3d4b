"""Review fix of the rectifier: no zero-disparity switch, so f * B / d (what Rectifier reports) is always the depth."""

import cv2
import numpy as np
import pytest

from endo3r.backends.rectify import Rectifier, RectifyParams
from endo3r.data.schema import StereoCalibration


def _calib():
    K = np.array([[600.0, 0, 330.0], [0, 600.0, 250.0], [0, 0, 1]])
    K2 = np.array([[605.0, 0, 310.0], [0, 603.0, 262.0], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.01, -0.03, 0.005]))[0]
    return StereoCalibration(K, np.zeros(5), K2, np.zeros(5), R, np.array([-5.0, 0.1, 0.2]), (640, 512))


def test_zero_disparity_cannot_be_turned_off():
    with pytest.raises(TypeError, match="zero_disparity"):
        RectifyParams(zero_disparity=False)


def test_reported_intrinsics_and_baseline_give_the_depth():
    # Two cameras whose principal points differ: only a shared rectified cx makes f * B / (x_l - x_r) the depth.
    r = Rectifier(_calib(), RectifyParams(width=320, height=256))
    assert r.P1[0, 2] == pytest.approx(r.P2[0, 2])
    for X in ([3.0, -2.0, 50.0], [-10.0, 4.0, 80.0], [0.0, 0.0, 30.0]):
        Xl = r.R1 @ np.asarray(X)  # the point in the rectified left frame
        xl = r.P1 @ np.append(Xl, 1)
        xr = r.P2 @ np.append(Xl, 1)
        d = xl[0] / xl[2] - xr[0] / xr[2]
        assert r.K_rect[0, 0] * r.baseline_mm / d == pytest.approx(Xl[2], rel=1e-9)
