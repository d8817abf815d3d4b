"""A stage param no unit can run with (a misspelt backend, a zero stride, a missing weights file) is one error up
front, naming the config key: `prepare` refuses to plan the dataset before any raw data is rendered or any unit
runs, and `check-data` refuses to print the prepare command that would fail."""

from __future__ import annotations

import re

import pytest

from endo3r.data.check import plan_problem
from endo3r.paths import configs_dir
from pipeline.cli import main as pipeline

BAD = [
    ("stages.optical_flow.params.backend=rafft", r"stages\.optical_flow\.params\.backend must be 'dis' or 'raft'"),
    ("stages.optical_flow.params.strides=[1,0]", r"stages\.optical_flow\.params\.strides must be positive integers"),
    ("stages.stereo_depth.params.backend=sgmb", r"stages\.stereo_depth\.params\.backend must be 'sgbm' or"),
    ("stages.stereo_depth.params.scale=0", r"stages\.stereo_depth\.params\.scale must be an integer >= 1"),
    ("stages.video_depth.params.backend=sterio", r"stages\.video_depth\.params\.backend must be one of"),
    ("stages.rectify.params.width=0", r"stages\.rectify\.params\.width and height must be integers >= 1"),
    ("stages.pack.params.clip_len=1", r"stages\.pack\.params: clip_len must be >= 2"),
    ("stages.pack.params.depth_source=lidar", r"stages\.pack\.params\.depth_source must be one of"),
]


@pytest.mark.parametrize(("override", "message"), BAD)
def test_prepare_refuses_a_bad_stage_param_before_rendering_anything(tmp_path, capsys, override, message):
    raw = tmp_path / "raw"
    args = ["prepare", "--configs-dir", str(configs_dir()), "mix=synthetic", f"cache_root={tmp_path / 'cache'}"]
    assert pipeline([*args, f"datasets.synthetic.source.root={raw}", override]) != 0
    out = capsys.readouterr()
    assert re.search(message, out.out + out.err), out.out + out.err
    assert not raw.exists()  # the two synthetic sequences were not rendered for a run that cannot plan


@pytest.mark.parametrize(("override", "message"), BAD[::3])
def test_check_data_names_the_bad_param_instead_of_a_prepare_command(tmp_path, override, message):
    root = f"datasets.synthetic.source.root={tmp_path / 'raw'}"
    problem = plan_problem(configs_dir(), "synthetic", [root, override], ["synthetic"])
    assert problem is not None and problem.startswith("dataset synthetic: ")
    assert re.search(message, problem)
    assert plan_problem(configs_dir(), "synthetic", [root], ["synthetic"]) is None


def test_check_data_names_a_missing_weights_file(tmp_path):
    # a learned backend whose weights are not there: prepare would stop at planning, so check-data says so
    args = [f"datasets.synthetic.source.root={tmp_path / 'raw'}", "stages.optical_flow.params.backend=raft"]
    args.append(f"stages.optical_flow.params.raft.weights={tmp_path / 'raft_large.pth'}")
    problem = plan_problem(configs_dir(), "synthetic", args, ["synthetic"])
    assert problem is not None and "raft_large.pth" in problem and "raft.weights" in problem
