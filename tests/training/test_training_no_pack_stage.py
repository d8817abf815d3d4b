"""Training reads each dataset's `pack` output: a dataset yaml whose stages have no `pack` is named, by the path
`endo3r.data.check.dataset_yaml_path` gives (the one place that builds `<configs>/datasets/<id>.yaml`)."""

from __future__ import annotations

import re
import shutil

import pytest

from endo3r.data.layouts import write_layout
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.paths import configs_dir
from endo3r.training.data import find_pack_sources


def test_a_dataset_without_a_pack_stage_names_its_yaml(tmp_path):
    configs = tmp_path / "configs"
    shutil.copytree(configs_dir(), configs)
    yaml = configs / "datasets" / "videos.yaml"
    text = yaml.read_text().replace("video_depth, pack]", "video_depth]")
    yaml.write_text(text[: text.index("\n  pack:")] + "\n")  # its pack params would name an unknown stage
    clip = generate(SyntheticConfig(num_frames=3, width=32, height=24, rig="rectified", texture_face_px=16))
    write_layout(clip, "mono", tmp_path / "raw", index=1)
    overrides = [f"datasets.videos.source.root={tmp_path / 'raw'}", "stages.video_depth.params.backend=none"]
    expected = f"{yaml}: its stages ['rectify', 'optical_flow', 'video_depth'] do not include 'pack'"
    with pytest.raises(ValueError, match=f"^{re.escape(expected)}$"):
        find_pack_sources(configs, "videos", str(tmp_path / "cache"), overrides, 0)
