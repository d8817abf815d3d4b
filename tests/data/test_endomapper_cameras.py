"""Endomapper adapter: distorted COLMAP cameras go to `Sequence.colmap_camera` with K of the undistorted view;
PINHOLE / SIMPLE_PINHOLE cameras keep the plain K and no lens model."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from endo3r.data import open_dataset
from endo3r.data.schema import ColmapCamera

W, H = 64, 48


def write_model(root: Path, model: str, params: list[float]) -> Path:
    seq = root / "seq_a"
    (seq / "sparse" / "0").mkdir(parents=True)
    (seq / "images").mkdir()
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=W, height=H, params=params, camera_id=1))
    rec.add_image_with_trivial_frame(pycolmap.Image(name="f0.png", camera_id=1, image_id=1), pycolmap.Rigid3d())
    cv2.imwrite(str(seq / "images" / "f0.png"), np.zeros((H, W, 3), np.uint8))
    rec.write(str(seq / "sparse" / "0"))
    return root


@pytest.mark.parametrize(
    ("model", "params", "K"),
    [
        ("OPENCV_FISHEYE", [50.0, 48.0, 32.0, 24.0, -0.05, 0.01, 0.0, 0.0], [[50, 0, 31.5], [0, 48, 23.5], [0, 0, 1]]),
        ("SIMPLE_RADIAL", [45.0, 30.0, 25.0, 0.1], [[45, 0, 29.5], [0, 45, 24.5], [0, 0, 1]]),
        ("OPENCV", [50.0, 49.0, 32.0, 24.0, 0.1, -0.02, 1e-3, 0.0], [[50, 0, 31.5], [0, 49, 23.5], [0, 0, 1]]),
    ],
)
def test_distorted_camera_is_handed_to_rectify(tmp_path, model, params, K):
    (seq,) = open_dataset("endomapper", write_model(tmp_path, model, params), {})
    assert seq.colmap_camera == ColmapCamera(model, W, H, tuple(params))
    assert seq.raw_camera() is seq.colmap_camera and seq.omni is None
    frame = next(seq.frames())
    np.testing.assert_array_equal(frame.K, np.asarray(K, np.float64))
    assert seq.meta["camera_model"] == model and seq.meta["camera_params"] == params


@pytest.mark.parametrize(
    ("model", "params"), [("PINHOLE", [50.0, 48.0, 32.0, 24.0]), ("SIMPLE_PINHOLE", [50.0, 32.0, 24.0])]
)
def test_pinhole_camera_has_no_lens_model(tmp_path, model, params):
    (seq,) = open_dataset("endomapper", write_model(tmp_path, model, params), {})
    assert seq.colmap_camera is None and seq.raw_camera() is None
    fy = params[1] if model == "PINHOLE" else params[0]
    np.testing.assert_array_equal(next(seq.frames()).K, [[50.0, 0, 31.5], [0, fy, 23.5], [0, 0, 1]])


def test_sequence_with_two_lens_models_is_an_error(tmp_path):
    (seq,) = open_dataset("endomapper", write_model(tmp_path, "SIMPLE_RADIAL", [45.0, 30.0, 25.0, 0.1]), {})
    from endo3r.data.layouts import C3VD_OMNI

    seq.omni = C3VD_OMNI
    with pytest.raises(ValueError, match=r"endomapper/seq_a: both omni and colmap_camera are set"):
        seq.raw_camera()


def test_check_data_line_names_the_lens_model(tmp_path):
    from endo3r.data.check import _camera

    (fisheye,) = open_dataset(
        "endomapper", write_model(tmp_path / "a", "OPENCV_FISHEYE", [50.0, 48.0, 32.0, 24.0] + [0.0] * 4), {}
    )
    (pinhole,) = open_dataset("endomapper", write_model(tmp_path / "b", "PINHOLE", [50.0, 48.0, 32.0, 24.0]), {})
    assert _camera(fisheye) == "mono + OPENCV_FISHEYE lens"
    assert _camera(pinhole) == "mono"
