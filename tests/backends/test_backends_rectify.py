"""Rectification against analytic stereo scenes: epipolar alignment, rectified ground-truth depth, errors."""

import cv2
import numpy as np
import pytest
from backend_scenes import make_stereo_scene, render_rectified_depth

from endo3r.backends.rectify import Rectifier, RectifyParams, scale_intrinsics
from endo3r.data.schema import StereoCalibration


def vertical_disparity(left_r: np.ndarray, right_r: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """|dy| of corners tracked from the rectified left to the rectified right view."""
    g0 = cv2.cvtColor(left_r, cv2.COLOR_RGB2GRAY)
    g1 = cv2.cvtColor(right_r, cv2.COLOR_RGB2GRAY)
    p0 = cv2.goodFeaturesToTrack(g0, 300, 0.001, 7, mask=mask.astype(np.uint8) * 255)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, winSize=(21, 21), maxLevel=3)
    # Keep matches that track back to where they started (drops mismatches on faint texture).
    p0b, stb, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, winSize=(21, 21), maxLevel=3)
    ok = (st.ravel() == 1) & (stb.ravel() == 1) & (np.linalg.norm((p0b - p0)[:, 0], axis=-1) < 0.2)
    assert ok.sum() > 50
    return np.abs((p1 - p0)[ok, 0, 1])


@pytest.mark.parametrize("native", [(320, 256), (640, 512)])
def test_rectified_rows_align_and_depth_moves_into_rectified_frame(native):
    scene = make_stereo_scene(size=native)
    rect = Rectifier(scene.calib, RectifyParams(width=320, height=256))
    left_r, right_r = rect.rectify_pair(scene.left, scene.right)
    assert left_r.shape == (256, 320, 3) and left_r.dtype == np.uint8
    # Raw views are misaligned by the rig rotation/distortion; after rectification rows agree.
    dy_raw = vertical_disparity(
        cv2.resize(scene.left, (320, 256)), cv2.resize(scene.right, (320, 256)), np.ones((256, 320), bool)
    )
    dy = vertical_disparity(left_r, right_r, rect.valid_left)
    print(f"vertical disparity raw {dy_raw.mean():.3f} px, rectified mean {dy.mean():.3f} px")
    assert dy_raw.mean() > 1.0
    assert dy.mean() < 0.5 and np.percentile(dy, 90) < 0.5
    assert rect.baseline_mm == pytest.approx(np.linalg.norm(scene.calib.T), rel=1e-6)
    # GT depth moved through R1 and the rectification map equals an exact render from the rectified camera.
    gt = render_rectified_depth(scene, rect)
    moved = rect.rectify_depth(scene.depth_left, scene.calib.K_left, scene.calib.dist_left)
    m = (gt > 0) & (moved > 0)
    assert m.mean() > 0.9
    rel = np.abs(moved[m] - gt[m]) / gt[m]
    assert rel.mean() < 2e-3 and rel.max() < 1e-2


def test_R1_carries_left_points_into_rectified_frame():
    scene = make_stereo_scene()
    rect = Rectifier(scene.calib)
    # A raw-left point projects in the rectified left view through K_rect @ R1, and in the rectified right view
    # both through P2 (which takes rectified-left coordinates) and through the right camera's own rotation R2.
    X = np.array([3.0, -2.0, 50.0])
    u_l = rect.K_rect @ (rect.R1 @ X)
    u_r = rect.P2 @ np.append(rect.R1 @ X, 1.0)
    X_r = scene.calib.R @ X + scene.calib.T
    u_r2 = rect.P2[:, :3] @ (rect.R2 @ X_r)
    np.testing.assert_allclose(u_r2[:2] / u_r2[2], u_r[:2] / u_r[2], atol=1e-6)
    assert u_l[1] / u_l[2] == pytest.approx(u_r[1] / u_r[2], abs=1e-6)
    disp = u_l[0] / u_l[2] - u_r[0] / u_r[2]
    assert disp == pytest.approx(rect.K_rect[0, 0] * rect.baseline_mm / (rect.R1 @ X)[2], rel=1e-6)


def test_already_rectified_is_resize_only():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (128, 160, 3), dtype=np.uint8)
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 63.5], [0, 0, 1]])
    rect = Rectifier.already_rectified(K, 5.0, (160, 128), RectifyParams(width=320, height=256))
    left_r, right_r = rect.rectify_pair(img, img)
    np.testing.assert_array_equal(left_r, cv2.resize(img, (320, 256), interpolation=cv2.INTER_AREA))
    np.testing.assert_allclose(rect.K_rect, scale_intrinsics(K, (160, 128), (320, 256)))
    assert rect.K_rect[0, 2] == pytest.approx(159.5)
    np.testing.assert_array_equal(rect.R1, np.eye(3))
    depth = np.full((128, 160), 40.0, np.float32)
    depth[:10] = 0
    out = rect.rectify_depth(depth)
    assert out.shape == (256, 320)
    assert np.all(out[20:] == pytest.approx(40.0)) and np.all(out[:20] == 0)


def test_already_rectified_pair_of_another_aspect_is_centre_cropped_with_square_pixels():
    # Hamlyn's 640x288 rectified pairs: a plain resize to 320x256 made fy = 1.78 fx
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 143.5], [0, 0, 1]])
    rect = Rectifier.already_rectified(K, 5.3, (640, 288), RectifyParams(width=320, height=256))
    assert rect.K_rect[0, 0] == pytest.approx(rect.K_rect[1, 1]) and rect.K_rect[0, 0] == pytest.approx(600 * 8 / 9)
    # the 360 x 288 centre: columns 140..499 of the native view, scaled by 320 / 360
    assert rect.K_rect[0, 2] == pytest.approx((319.5 - 140 + 0.5) * 8 / 9 - 0.5)
    assert rect.K_rect[1, 2] == pytest.approx(127.5)
    assert rect.P2[0, 3] == pytest.approx(-rect.K_rect[0, 0] * 5.3)  # depth = f B / d with the cropped f
    # a vertical stripe at native column c lands where K_rect projects its ray: u' = (c - 140 + 0.5) * 8 / 9 - 0.5
    img = np.zeros((288, 640, 3), np.uint8)
    img[:, 302:320] = 255  # 18 native columns -> 16 working ones
    left, _ = rect.rectify_pair(img, img)
    lit = np.flatnonzero(left[128, :, 0] > 127)
    assert (lit[0], lit[-1] + 1) == (144, 160)  # (302 - 140) * 8 / 9 = 144, (320 - 140) * 8 / 9 = 160
    # ground-truth depth follows the same crop: a step at native row 144 / column 320 moves with it
    depth = np.full((288, 640), 50.0, np.float32)
    depth[:, 320:] = 80.0
    z = rect.rectify_depth(depth)
    assert np.all(z[:, :159] == pytest.approx(50.0)) and np.all(z[:, 161:] == pytest.approx(80.0))


def test_bad_inputs_raise_clear_errors():
    scene = make_stereo_scene()
    rect = Rectifier(scene.calib)
    with pytest.raises(ValueError, match="640x512"):
        rect.rectify_pair(cv2.resize(scene.left, (640, 512)), scene.right)
    c = scene.calib
    vertical = StereoCalibration(
        c.K_left, c.dist_left, c.K_right, c.dist_right, np.eye(3), np.array([0.0, -5.0, 0.0]), c.image_size
    )
    with pytest.raises(ValueError, match="vertical"):
        Rectifier(vertical)
    with pytest.raises(ValueError, match="baseline"):
        Rectifier.already_rectified(np.eye(3), 0.0, (320, 256))
