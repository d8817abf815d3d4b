"""Regression tests of the data-prep stages found in review: ground truth that must sit where `K` says it looks,
and raw-data errors that must name the frame."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
import pytest

from endo3r.backends.h5io import FramesH5
from endo3r.data.schema import DataError, Frame, Sequence
from pipeline import UnitContext
from stages import rectify

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "backends"))
from backend_scenes import ListSequence, make_stereo_scene  # noqa: E402

LOG = logging.getLogger(__name__)


def _rectify(seq: Sequence, out: Path, width: int, height: int) -> FramesH5:
    out.mkdir(parents=True)
    ctx = UnitContext(
        "test", seq.id, rectify.Params(width=width, height=height, fov=False), None, out, {"raw": seq}, LOG
    )
    rectify.run_unit(ctx)
    return FramesH5(out / "rectify.h5")


def test_mono_depth_gt_is_resized_by_pixel_centres_like_K(tmp_path):
    """A depth ramp along x (z = z0 + g * x_raw) at 4x the working size: the working depth at pixel u must be the ramp
    where K says u looks, x_raw = (u + 0.5) * 4 - 0.5 (cv2.resize's pixel centres, which crop_intrinsics uses).
    Nearest sampling can be off by at most half a raw pixel (0.125 working px); INTER_NEAREST was 0.375 px off."""
    w, h, s, z0, g = 320, 256, 4, 50.0, 0.05
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    xs = np.arange(w, dtype=np.float32)
    ys = np.arange(h, dtype=np.float32)
    K = np.array([[300.0, 0, 0.5 * (w - 1)], [0, 300.0, 0.5 * (h - 1)], [0, 0, 1]])
    frames = [
        Frame(index=0, image=image, K=K, depth_gt=np.tile(z0 + g * xs, (h, 1))),
        Frame(index=1, image=image, K=K, depth_gt=np.tile((z0 + g * ys)[:, None], (1, w))),
    ]
    seq = ListSequence(dataset="test", id="ramp", root=tmp_path, items=frames)
    out = _rectify(seq, tmp_path / "rect", w // s, h // s)
    K_work = np.asarray(out.attrs["K"])
    depth = out.read("depth_gt")
    # Where each working pixel looks on the raw grid, by K (pixel-centre convention).
    u = np.arange(w // s)
    x_raw = (u - K_work[0, 2]) / K_work[0, 0] * K[0, 0] + K[0, 2]
    np.testing.assert_allclose(x_raw, (u + 0.5) * s - 0.5, atol=1e-9)
    offset_x = ((depth[0] - z0) / g - x_raw[None, :]).mean()  # raw px
    v = np.arange(h // s)
    y_raw = (v - K_work[1, 2]) / K_work[1, 1] * K[1, 1] + K[1, 2]
    offset_y = ((depth[1] - z0) / g - y_raw[:, None]).mean()
    print(f"depth_gt offset from where K looks: x {offset_x:+.3f}, y {offset_y:+.3f} raw px")
    assert abs(offset_x) <= 0.5 + 1e-3 and abs(offset_y) <= 0.5 + 1e-3


def test_stereo_frame_of_the_wrong_size_is_a_data_error_naming_the_frame(tmp_path):
    scene = make_stereo_scene(size=(160, 128), ideal=True)
    good = Frame(index=0, image=scene.left, image_right=scene.right)
    bad = Frame(index=1, image=scene.left[:, :150].copy(), image_right=scene.right)
    seq = ListSequence(dataset="test", id="pair", root=tmp_path, stereo=scene.calib, items=[good, bad])
    with pytest.raises(DataError, match=r"frame 1: .*150x128"):
        _rectify(seq, tmp_path / "rect", 160, 128)


def test_mono_depth_gt_unknown_values_become_zero_like_the_stereo_path(tmp_path):
    w, h = 64, 48
    image = np.full((h, w, 3), 120, np.uint8)
    depth = np.full((h, w), 40.0, np.float32)
    depth[:8] = np.nan
    depth[8:16] = np.inf
    depth[16:24] = -5.0
    seq = ListSequence(dataset="test", id="holes", root=tmp_path, items=[Frame(index=0, image=image, depth_gt=depth)])
    out = _rectify(seq, tmp_path / "rect", w, h).read("depth_gt", 0)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out[:24], 0.0)
    np.testing.assert_array_equal(out[24:], 40.0)
