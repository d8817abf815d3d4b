"""Stage `stereo_depth` at scale > 1: no label outside rectify's valid_area at any scale, and fine_sgbm scales the
disparity range and speckle filter with the grid while block and penalties stay per pixel."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest

from endo3r.backends.h5io import FramesH5, FramesH5Writer
from endo3r.backends.stereo_depth import SGBMParams
from endo3r.data import open_dataset
from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from pipeline import UnitContext, UpstreamUnit
from stages import rectify, stereo_depth
from stages.stereo_depth import fine_sgbm

W, H, FRAMES = 80, 64, 2
LOG = logging.getLogger(__name__)


def _run(stage, params, out_dir, inputs, runtime=None) -> UpstreamUnit:
    out_dir.mkdir(parents=True)
    info = stage.run_unit(UnitContext("synthetic", "unit", params, runtime, out_dir, inputs, LOG))
    return UpstreamUnit(dir=out_dir, files={p.name: p for p in out_dir.iterdir()}, info=info)


def _with_area(up: UpstreamUnit, area: np.ndarray, out_dir) -> UpstreamUnit:
    """A copy of a rectify unit whose valid_area is `area` (a scope's field of view)."""
    src = FramesH5(up.files["rectify.h5"])
    out_dir.mkdir(parents=True)
    with FramesH5Writer(out_dir / "rectify.h5", dtypes={"depth_gt": "float32", "T_wc": "float64"}) as w:
        for name in src.keys():
            w.append(name, area[None] if name == "valid_area" else src.read(name))
        w.attrs.update(src.attrs)
    return UpstreamUnit(dir=out_dir, files={"rectify.h5": out_dir / "rectify.h5"}, info=up.info)


@pytest.mark.parametrize("scale", [1, 2])
def test_no_stereo_depth_outside_the_field_of_view(tmp_path, scale):
    """rectify's valid_area says which pixels see the scene; stereo_depth's docstring and the stage's version-2 note
    promise no label outside it, at every scale (the fine path reduces to the working grid and must mask there)."""
    cfg = SyntheticConfig(num_frames=FRAMES, width=2 * W, height=2 * H, texture_face_px=96, vessel_trees=10, seed=5)
    save_npz(generate(cfg), tmp_path / "raw" / "sequence_0005.npz")
    (seq,) = open_dataset("synthetic_npz", tmp_path / "raw", {})
    rect = _run(rectify, rectify.Params(width=W, height=H), tmp_path / "rectify", {"raw": seq})
    area = np.ones((H, W), bool)
    area[:, W // 2 :] = False  # the right half is "surround"
    ups = {"raw": seq, "rectify": _with_area(rect, area, tmp_path / "rectify_fov")}
    up = _run(stereo_depth, stereo_depth.Params(scale=scale), tmp_path / "sd", ups, stereo_depth.Runtime(threads=1))
    h5 = FramesH5(up.files["stereo_depth.h5"])
    valid, depth = h5.read("valid"), h5.read("depth_stereo")
    assert valid[:, area].mean() > 0.3  # the stage did match inside
    assert not valid[:, ~area].any() and (depth[:, ~area] == 0).all()


def test_fine_sgbm_scales_disparity_range_and_speckle_filter():
    """At scale s the same scene depths are s times the disparity, so the search range, the speckle area (x s^2)
    and the speckle disparity variation (x s) move with it; block and penalties stay per pixel."""
    p = SGBMParams()
    assert fine_sgbm(p, 3) == replace(
        p, num_disparities=3 * p.num_disparities, min_disparity=3 * p.min_disparity,
        speckle_window=9 * p.speckle_window, speckle_range=3 * p.speckle_range,
    )  # fmt: skip
    assert fine_sgbm(p, 1) is p
