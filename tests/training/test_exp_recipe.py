"""`exp=` names a recipe or a free run name: the recipe layers are logged, a missing recipe file is warned about with
the recipes there and a "did you mean", and the full model is not trained on a CPU nobody asked for."""

from __future__ import annotations

import logging
import shutil

import pytest
from _train_shards import REPO, tiny_overrides

from endo3r.model.config import load_model_config
from endo3r.training import train
from endo3r.training.train import check_model_fits_accelerator, compose, main

LOGGER = "endo3r.training.train"


@pytest.fixture
def train_dir(tmp_path):
    """A configs/train folder of the real default.yaml and two recipes, `debug` and `demo`."""
    folder = tmp_path / "configs" / "train"
    folder.mkdir(parents=True)
    shutil.copy(REPO / "configs" / "train" / "default.yaml", folder / "default.yaml")
    (folder / "debug.yaml").write_text("model: tiny\ntrainer:\n  max_steps: 7\n")
    (folder / "demo.yaml").write_text("model: tiny\n")
    return folder


def _messages(caplog, level=logging.WARNING) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == level]


def test_the_recipe_layers_are_logged(train_dir, monkeypatch, caplog):
    monkeypatch.chdir(train_dir.parents[1])
    with caplog.at_level(logging.INFO, logger=LOGGER):
        cfg = compose(["exp=debug", "optim.lr=1e-4"], train_dir=train_dir)
    assert cfg.trainer.max_steps == 7
    assert "recipe: configs/train/default.yaml + configs/train/debug.yaml + command line (exp, optim.lr)" in (
        _messages(caplog, logging.INFO)
    )
    assert not _messages(caplog)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger=LOGGER):
        compose([], train_dir=train_dir)  # exp=default: default.yaml is the recipe, nothing missing
    assert _messages(caplog, logging.INFO) == ["recipe: configs/train/default.yaml"] and not _messages(caplog)


def test_a_misspelt_exp_warns_naming_the_file_the_recipes_and_the_close_one(train_dir, monkeypatch, caplog):
    monkeypatch.chdir(train_dir.parents[1])
    with caplog.at_level(logging.INFO, logger=LOGGER):
        cfg = compose(["exp=debgu", "mix=synthetic"], train_dir=train_dir)
    assert cfg.model == "full" and cfg.run_dir == "runs/synthetic/debgu"  # still allowed: a free run name
    assert "recipe: configs/train/default.yaml + command line (exp, mix)" in _messages(caplog, logging.INFO)
    (warning,) = _messages(caplog)
    assert warning.startswith("exp=debgu: configs/train/debgu.yaml does not exist; using configs/train/default.yaml")
    assert "model=full" in warning and "trainer.accelerator=auto" in warning
    assert "recipes there: debug, demo;" in warning
    assert warning.endswith("did you mean exp=debug?")
    assert "names the run after MIX" not in warning


def test_a_free_run_name_warns_without_a_guess(train_dir, caplog):
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        compose(["exp=abl_conf", "mix=hybrid"], train_dir=train_dir)
    (warning,) = _messages(caplog)
    assert "abl_conf.yaml does not exist" in warning and "recipes there: debug, demo" in warning
    assert "did you mean" not in warning and "names the run after MIX" not in warning


def test_exp_defaulted_to_the_mix_says_so(train_dir, caplog):
    """`make train EXPP=debug`: make's EXP falls back to MIX, so exp equals the mix name."""
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        compose(["mix=synthetic", "exp=synthetic"], train_dir=train_dir)
    (warning,) = _messages(caplog)
    assert "synthetic.yaml does not exist" in warning and "names the run after MIX when EXP is not given" in warning


def test_the_real_recipes_are_offered(caplog):
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        compose(["exp=debgu"])
    (warning,) = _messages(caplog)
    real = sorted(p.stem for p in (REPO / "configs" / "train").glob("*.yaml") if p.stem != "default")
    assert f"recipes there: {', '.join(real)};" in warning and "did you mean exp=debug?" in warning


@pytest.fixture(scope="module")
def full_model_cfg() -> dict:
    return load_model_config("full", []).to_dict()


def test_full_model_on_an_unchosen_cpu_is_an_error(full_model_cfg):
    cfg = compose(["exp=default"])
    assert cfg.trainer.accelerator == "auto"
    with pytest.raises(ValueError, match=r"trainer\.accelerator=auto found no GPU.*model=full.*EXP=debug") as err:
        check_model_fits_accelerator(cfg, full_model_cfg, found="cpu")
    assert "extremely slow and memory-hungry" in str(err.value)
    assert "pass trainer.accelerator=cpu" in str(err.value)
    check_model_fits_accelerator(cfg, full_model_cfg, found="gpu")  # a GPU machine: nothing to say


def test_full_model_on_a_chosen_cpu_warns(full_model_cfg, caplog):
    cfg = compose(["trainer.accelerator=cpu"])
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        check_model_fits_accelerator(cfg, full_model_cfg, found="cpu")
    (warning,) = _messages(caplog)
    assert "extremely slow and memory-hungry" in warning and "EXP=debug" in warning
    assert "trainer.accelerator=cpu asks" in warning


def test_the_tiny_model_on_the_cpu_is_fine(caplog):
    cfg = compose(["exp=debug"])
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        check_model_fits_accelerator(cfg, load_model_config(cfg.model, []).to_dict(), found="cpu")
        check_model_fits_accelerator(compose(["model=tiny"]), load_model_config("tiny", []).to_dict(), found="cpu")
    assert not _messages(caplog)


def test_the_command_line_stops_before_writing_the_run_folder(shards, tmp_path, monkeypatch, capsys):
    """The entry point on a machine without a GPU (forced here): exit status 2, the message, no config.yaml."""
    monkeypatch.setattr(train, "accelerator_found", lambda: "cpu")
    run_dir = tmp_path / "run"
    argv = tiny_overrides(shards, run_dir, "model=full", "trainer.accelerator=auto")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "error: trainer.accelerator=auto found no GPU" in err and "EXP=debug" in err
    assert not (run_dir / "config.yaml").exists()
