"""Rectification conventions the other rectify tests leave open: a skewed K rescaled anisotropically still
projects where the resize carries the pixel, crop_intrinsics follows crop_resize on an odd crop, and valid_left and
FinePairs.valid hold only pixels sampled wholly inside the raw image, so no black-border blend is taken for scene."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endo3r.backends.rectify import FinePairs, Rectifier, RectifyParams, crop_intrinsics, crop_resize, scale_intrinsics
from endo3r.data.schema import Frame, Sequence, StereoCalibration


def _calib(w=320, h=256) -> StereoCalibration:
    f = 0.82 * w
    K1 = np.array([[f, 0, w / 2 - 0.5 + 3.0], [0, f * 1.01, h / 2 - 0.5 - 2.0], [0, 0, 1]])
    K2 = np.array([[f * 1.01, 0, w / 2 - 0.5 - 4.0], [0, f * 1.02, h / 2 - 0.5 + 3.0], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.015]))[0]
    return StereoCalibration(
        K_left=K1, dist_left=np.array([-0.08, 0.02, 0.001, -0.0005, 0.0]), K_right=K2,
        dist_right=np.array([-0.06, 0.015, -0.0008, 0.0004, 0.0]), R=R, T=np.array([-5.0, 0.15, 0.1]),
        image_size=(w, h),
    )  # fmt: skip


def test_scale_intrinsics_moves_a_skewed_projection_with_the_pixels():
    """A skewed K (EndoVis17's Camera-*-Alpha) rescaled anisotropically must still project a point onto the pixel
    the resize carries it to: the skew term feeds x, so it scales with sx, not sy."""
    K = np.array([[500.0, 4.0, 319.5], [0.0, 480.0, 255.5], [0.0, 0.0, 1.0]])
    src, dst = (640, 512), (320, 384)
    sx, sy = dst[0] / src[0], dst[1] / src[1]
    X = np.array([12.0, -7.0, 60.0])
    u, v, _ = K @ (X / X[2])
    want = ((u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5)
    got = (scale_intrinsics(K, src, dst) @ (X / X[2]))[:2]
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_crop_intrinsics_follows_crop_resize_on_an_odd_crop():
    """crop_resize cuts (w - cw) // 2 columns on the left; K's principal point must move by exactly that, or every
    mono sequence whose crop is odd is off by half a pixel."""
    h, w = 256, 323  # crop to 320 wide: 3 columns go, 1 of them on the left
    img = np.zeros((h, w), np.uint8)
    x0, y0 = 200, 100
    img[y0, x0] = 255
    out = crop_resize(img, (256, 320), cv2.INTER_AREA)
    ys, xs = np.nonzero(out)
    K = np.array([[300.0, 0, x0], [0, 300.0, y0], [0, 0, 1]])
    K2 = crop_intrinsics(K, (w, h), (320, 256))
    assert (xs[0], ys[0]) == (x0 - 1, y0)
    np.testing.assert_allclose(K2[:2, 2], [xs[0], ys[0]], atol=1e-9)


def test_valid_left_holds_only_pixels_sampled_wholly_inside_the_raw_image():
    """valid_left (rectify's valid_area) must not include rectified pixels whose bilinear sample reaches past the
    last raw row/column: those blend with the black border and are not scene."""
    rect = Rectifier(_calib(), RectifyParams(width=320, height=256, alpha=1.0))
    white = np.full((256, 320, 3), 255, np.uint8)
    out = rect.rectify_image(white, "left")[..., 0]
    assert not rect.valid_left.all()  # alpha=1: there is an uncovered border
    assert (out[rect.valid_left] == 255).all(), np.unique(out[rect.valid_left])[:5]


def test_fine_pairs_valid_excludes_the_uncovered_border(tmp_path: Path):
    """stereo_depth at scale > 1 masks its matches with FinePairs.valid; with rectify's alpha=1 K the fine grid has
    uncovered corners that must be invalid (they are black in the fine views)."""
    cal = _calib(640, 512)
    work = Rectifier(cal, RectifyParams(width=320, height=256, alpha=1.0))
    seq = Sequence(dataset="t", id="s", root=tmp_path, stereo=cal)
    img = np.full((512, 640, 3), 255, np.uint8)
    first = Frame(index=0, image=img, image_right=img)
    fine = FinePairs(seq, first, work.K_rect, work.R1, work.size, 2)
    left, _ = fine.pair(first)
    assert not fine.valid.all()
    assert (left[..., 0][~fine.valid] < 255).mean() > 0.9
    assert (left[..., 0][fine.valid] == 255).all()
