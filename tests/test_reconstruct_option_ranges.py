"""reconstruct's points.ply and field-of-view options out of range are refused before anything is read or loaded
(the input and checkpoint here do not exist), naming the option as typed and the valid range."""

from __future__ import annotations

import math

import pytest

import endo3r.reconstruct as reconstruct
from endo3r.export.writer import ResultWriter

BAD = [
    (
        "conf_thresh=nan",
        r"conf_thresh=nan: expected a number >= 0 \(the model's confidence is >= 1, so a value below 1",
    ),
    ("conf_thresh=-1", r"conf_thresh=-1.0: expected a number >= 0"),
    ("ply_voxel=0", r"ply_voxel=0.0: expected a positive voxel size"),
    ("ply_voxel=inf", r"ply_voxel=inf: expected a positive voxel size"),
    ("ply_min_views=-1", r"ply_min_views=-1: expected >= 1"),
    ("ply_min_views=3", r"ply_min_views=3 filters voxels: it needs ply_voxel=<size>"),
    ("ply_min_neighbors=30", r"ply_min_neighbors=30: expected 0..26"),
    ("ply_min_neighbors=4", r"ply_min_neighbors=4 filters voxels: it needs ply_voxel=<size>"),
    ("fov_params={dark_dn: -5}", r"fov_params.dark_dn: expected a grey level in \[0, 255\), got -5"),
]


@pytest.mark.parametrize(("option", "message"), BAD)
def test_an_option_out_of_range_is_named_before_the_model_loads(tmp_path, option, message):
    args = [f"input={tmp_path / 'missing.mp4'}", f"ckpt={tmp_path / 'missing.pth'}", f"out={tmp_path / 'out'}"]
    extra = ["ply_voxel=0.01"] if option.startswith("ply_min_neighbors=30") else []
    with pytest.raises(ValueError, match=message):
        reconstruct.main([*args, *extra, option])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("value", "shown"), [(math.nan, "nan"), (-0.5, "-0.5")])
def test_the_writer_refuses_the_thresholds_reconstruct_refuses(tmp_path, value, shown):
    """One range for reconstruct and for a caller of the writer (the demo, save_results): >= 0 and finite."""
    with pytest.raises(ValueError, match=rf"^ResultWriter: conf_thresh={shown}: expected a number >= 0"):
        ResultWriter(tmp_path / "out", conf_thresh=value, preview=False)
    assert list(tmp_path.iterdir()) == []
