"""COLMAP lens undistortion maps against independent references: OpenCV's fisheye model, the SIMPLE_RADIAL and RADIAL
equations (including a fold-over), and the omnidirectional maps through the shared dispatcher."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from endo3r.backends import omni
from endo3r.backends.undistort import colmap_pinhole_view, colmap_project, colmap_undistort_maps, undistort_maps
from endo3r.data.layouts import C3VD_OMNI
from endo3r.data.schema import ColmapCamera

W, H = 96, 80


def pinhole_pixels(w: int, h: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([u, v], axis=-1).reshape(-1, 2)


def test_pinhole_view_is_the_camera_focal_at_opencv_pixel_centres():
    cam = ColmapCamera("OPENCV_FISHEYE", W, H, (70.0, 66.0, 48.0, 40.0, -0.05, 0.01, 0.0, 0.0))
    K = colmap_pinhole_view(cam)
    np.testing.assert_array_equal(K, [[70.0, 0.0, 47.5], [0.0, 66.0, 39.5], [0.0, 0.0, 1.0]])


def test_fisheye_maps_match_opencv_fisheye_model():
    D = np.array([-0.05, 0.012, 0.003, -0.001])
    cam = ColmapCamera("OPENCV_FISHEYE", W, H, (70.0, 66.0, 48.0, 40.0, *D))
    K = colmap_pinhole_view(cam)
    mx, my, valid = colmap_undistort_maps(cam, K, (W, H))
    # OpenCV's fisheye model with the same K (OpenCV pixel centres) and k1..k4: x_d = theta_d / r * x.
    norm = (pinhole_pixels(W, H) - K[:2, 2]) / [K[0, 0], K[1, 1]]
    ref = cv2.fisheye.distortPoints(norm.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    assert valid.all()  # barrel lens, same focal: every pinhole ray lands inside the raw image
    np.testing.assert_allclose(mx.ravel(), ref[:, 0], atol=2e-3)
    np.testing.assert_allclose(my.ravel(), ref[:, 1], atol=2e-3)
    # And projecting 3D points directly agrees with the maps' model.
    X = np.array([[3.0, -2.0, 20.0], [0.0, 0.0, 5.0]])
    pix, ok = colmap_project(cam, X)
    ref = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)[0].reshape(-1, 2)
    assert ok.all()
    np.testing.assert_allclose(pix, ref, atol=1e-6)


def test_simple_radial_maps_match_the_equations_and_mark_unsourced_pixels():
    f, cx, cy, k = 60.0, 48.0, 40.0, 0.3  # pincushion: the border of the same-focal view has no raw pixel
    cam = ColmapCamera("SIMPLE_RADIAL", W, H, (f, cx, cy, k))
    K = colmap_pinhole_view(cam)
    mx, my, valid = colmap_undistort_maps(cam, K, (W, H))
    xy = (pinhole_pixels(W, H) - K[:2, 2]) / f
    r2 = (xy**2).sum(axis=1, keepdims=True)
    raw = f * xy * (1 + k * r2) + K[:2, 2]
    inside = (raw[:, 0] >= 0) & (raw[:, 0] <= W - 1) & (raw[:, 1] >= 0) & (raw[:, 1] <= H - 1)
    margin = np.minimum.reduce([raw[:, 0], W - 1 - raw[:, 0], raw[:, 1], H - 1 - raw[:, 1]])
    clear = np.abs(margin) > 1e-6  # leave pixels landing exactly on the border out of the comparison
    np.testing.assert_array_equal(valid.ravel()[clear], inside[clear])
    assert 0.2 < valid.mean() < 0.95
    np.testing.assert_allclose(mx.ravel()[inside], raw[inside, 0], atol=1e-3)
    np.testing.assert_allclose(my.ravel()[inside], raw[inside, 1], atol=1e-3)
    assert (mx.ravel()[~valid.ravel()] == -1).all() and (my.ravel()[~valid.ravel()] == -1).all()


def test_radial_fold_over_is_invalid():
    # RADIAL r_d = r (1 + k1 r^2 + k2 r^4) with k2 = 0 peaks at r = 1 / sqrt(3 |k1|): beyond it two rays share a raw
    # pixel and the model's inverse gives the inner one, so the round trip fails there.
    f, k1 = 40.0, -0.3
    cam = ColmapCamera("RADIAL", W, H, (f, 48.0, 40.0, k1, 0.0))
    K = colmap_pinhole_view(cam)
    _, _, valid = colmap_undistort_maps(cam, K, (W, H))
    r = np.linalg.norm((pinhole_pixels(W, H) - K[:2, 2]) / f, axis=1)
    r_fold = 1.0 / np.sqrt(3 * abs(k1))
    assert r.max() > 1.2 * r_fold  # the view does reach past the fold
    np.testing.assert_array_equal(valid.ravel()[r < 0.95 * r_fold], True)
    np.testing.assert_array_equal(valid.ravel()[r > 1.05 * r_fold], False)


def test_dispatch_to_the_omni_model_and_unknown_models():
    K = omni.pinhole_view(C3VD_OMNI)
    size = (C3VD_OMNI.width // 8, C3VD_OMNI.height // 8)
    got = undistort_maps(C3VD_OMNI, K, size)
    ref = omni.undistort_maps(C3VD_OMNI, K, size)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="unsupported camera model dict"):
        undistort_maps({}, K, size)
    with pytest.raises(ValueError, match=r"pycolmap cannot build model 'NOT_A_MODEL'"):
        colmap_pinhole_view(ColmapCamera("NOT_A_MODEL", W, H, (1.0,)))
