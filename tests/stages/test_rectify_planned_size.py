"""A working size the network cannot train on is refused when the dataset is planned: before, prepare rectified,
depth-labelled and packed clips at `stages.rectify.params.width=81` and the mismatch showed only at training start."""

from __future__ import annotations

import pytest

from endo3r.data.check import plan_problem
from endo3r.paths import configs_dir
from pipeline.cli import main as pipeline
from stages import rectify


@pytest.mark.parametrize(
    ("key", "value", "nearest"), [("width", 81, "80 or 96"), ("height", 70, "64 or 80"), ("height", 8, "16")]
)
def test_a_size_off_the_patch_grid_is_refused_with_the_nearest_valid_ones(key, value, nearest):
    with pytest.raises(ValueError, match=rf"stages\.rectify\.params\.{key}={value} is not a multiple of 16.*"):
        rectify.check_planned_params(rectify.Params(**{key: value}))
    with pytest.raises(ValueError, match=rf"nearest: {nearest}$"):
        rectify.check_planned_params(rectify.Params(**{key: value}))


def test_sizes_on_the_patch_grid_pass_and_the_stage_plans_with_the_check():
    rectify.check_planned_params(rectify.Params(width=80, height=64))
    assert rectify.SPEC.check_params is rectify.check_planned_params


def test_prepare_refuses_width_81_before_rendering_anything(tmp_path, capsys):
    raw = tmp_path / "raw"
    args = ["prepare", "--configs-dir", str(configs_dir()), "mix=synthetic", f"cache_root={tmp_path / 'cache'}"]
    assert pipeline([*args, f"datasets.synthetic.source.root={raw}", "stages.rectify.params.width=81"]) != 0
    out = capsys.readouterr()
    assert "stages.rectify.params.width=81 is not a multiple of 16" in out.out + out.err
    assert not raw.exists()


def test_check_data_reports_the_size_too(tmp_path):
    root = f"datasets.synthetic.source.root={tmp_path / 'raw'}"
    problem = plan_problem(configs_dir(), "synthetic", [root, "stages.rectify.params.height=250"], ["synthetic"])
    assert problem is not None and "height=250 is not a multiple of 16" in problem and "nearest: 240 or 256" in problem


def test_the_written_out_patch_size_is_every_model_configs():
    """stages.rectify.MODEL_PATCH stands for ModelConfig.patch_size (not imported: the stage's strict-code key)."""
    from omegaconf import OmegaConf

    from endo3r.model.config import ModelConfig

    assert rectify.MODEL_PATCH == ModelConfig.patch_size
    for path in sorted((configs_dir() / "model").glob("*.yaml")):
        assert OmegaConf.load(path).get("patch_size", ModelConfig.patch_size) == rectify.MODEL_PATCH, path.name
