"""An export of a folder with one depth PNG missing names that frame (nerfstudio then gets no depth at all)."""

from __future__ import annotations

import json

from _gt_folder import gt_results, write_folder

from endo3r.export.scene import export_scene


def test_a_missing_depth_png_is_named_in_the_warning(tmp_path, caplog):
    out = tmp_path / "out"
    write_folder(gt_results(), out)
    (out / "depth" / "000001.png").unlink()
    with caplog.at_level("WARNING", logger="endo3r.export.scene"):
        export_scene(out, ["nerfstudio"])
    assert "depth/000001.png missing (1 of 3 frames)" in caplog.text
    frames = json.loads((out / "transforms.json").read_text())["frames"]
    assert len(frames) == 3 and not any("depth_file_path" in f for f in frames)
