"""A COLMAP undistortion map build constructs its `pycolmap.Camera` once (projection and back-projection share it)."""

from __future__ import annotations

import numpy as np
import pycolmap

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
