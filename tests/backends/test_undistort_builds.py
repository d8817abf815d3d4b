"""A COLMAP undistortion map build constructs its `pycolmap.Camera` once (projection and back-projection share it)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from endo3r.backends.undistort import colmap_pinhole_view, colmap_undistort_maps, undistort_maps
from endo3r.data.schema import ColmapCamera


def _count_cameras(monkeypatch) -> list[int]:
    built = [0]
    real = pycolmap.Camera

    def counting(*args, **kwargs):
        built[0] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(pycolmap, "Camera", counting)
    return built


def test_one_map_build_constructs_one_pycolmap_camera(monkeypatch):
    cam = ColmapCamera("OPENCV_FISHEYE", 48, 40, (35.0, 33.0, 24.0, 20.0, -0.05, 0.01, 0.0, 0.0))
    K = colmap_pinhole_view(cam)
    reference = colmap_undistort_maps(cam, K, (48, 40))
    built = _count_cameras(monkeypatch)
    maps = undistort_maps(cam, K, (48, 40))
    assert built[0] == 1
    for got, want in zip(maps, reference):  # sharing the camera changes nothing in the maps
        np.testing.assert_array_equal(got, want)
    assert maps[2].all()  # barrel lens at its own focal: every pinhole ray has a raw pixel (back-projection ran)


class _OffsetCamera:
    """A pinhole pycolmap.Camera stand-in whose back-projection is off by a fixed normalised (dx, dy)."""

    def __init__(self, K: np.ndarray, offset: tuple[float, float]):
        self.K, self.offset = K, np.asarray(offset)

    def img_from_cam(self, pts: np.ndarray) -> np.ndarray:
        uv = pts @ self.K.T
        return uv[:, :2] / uv[:, 2:] + 0.5  # COLMAP's pixel centres

    def cam_from_img(self, pix: np.ndarray) -> np.ndarray:
        xy = (pix - 0.5 - self.K[:2, 2]) / np.diag(self.K)[:2]
        return xy + self.offset


@pytest.mark.parametrize(("offset", "kept"), [((0.004, 0.0), True), ((0.0, 0.004), False)])
def test_the_roundtrip_error_is_in_pixels_of_each_axis(monkeypatch, offset, kept):
    # fx = 100, fy = 400: a 0.004 normalised miss is 0.4 px along x but 1.6 px along y (tolerance 1 px)
    import endo3r.backends.undistort as undistort

    K = np.array([[100.0, 0.0, 11.5], [0.0, 400.0, 9.5], [0.0, 0.0, 1.0]])
    monkeypatch.setattr(undistort, "colmap_camera_of", lambda cam: _OffsetCamera(K, offset))
    cam = ColmapCamera("PINHOLE", 24, 20, (100.0, 400.0, 12.0, 10.0))
    map_x, map_y, valid = colmap_undistort_maps(cam, K, (24, 20), roundtrip_tol_px=1.0)
    inner = valid[1:-1, 1:-1]  # the border rows / columns project onto the raw image's edge
    assert inner.all() if kept else not valid.any()
    if kept:
        u, v = np.meshgrid(np.arange(24.0), np.arange(20.0))
        np.testing.assert_allclose(map_x[valid], u[valid], atol=1e-5)
        np.testing.assert_allclose(map_y[valid], v[valid], atol=1e-5)
