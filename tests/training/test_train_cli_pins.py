"""Pins of the command-line layers: the reconstructor options shared by reconstruct / evaluate (their defaults,
what reaches the network and the Reconstructor, what is refused and when) and the train command line (recipes,
refusals before anything is written, resume choice, exit codes)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import os
import random
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from endo3r.model.memory_endo3r import Endo3RMemory
from endo3r.options import ReconstructorOptions, build_reconstructor, check_device, load_model, load_network
from endo3r.training import train
from endo3r.training.train import (
    VIT_L_DIM,
    TrainConfig,
    TrainerConfig,
    check_model_fits_accelerator,
    check_trainer,
    checkpoint_step,
    compose,
    main,
    resume_checkpoint,
    run,
    save_config,
)

REPO = Path(__file__).resolve().parents[2]

# --- reconstructor options ------------------------------------------------------------------------------------------


def _tiny(**kw) -> ReconstructorOptions:
    return ReconstructorOptions(random_init=True, model="tiny", **kw)


def _params(model: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in model.parameters()])


def test_the_default_options_refuse_to_run_without_a_checkpoint():
    # random weights are an explicit choice: a forgotten ckpt= must not give a run that looks like a working one
    with pytest.raises(ValueError, match=r"prog: ckpt=<file> is required \(or random_init=true"):
        load_network(ReconstructorOptions(model="tiny"), "prog")  # tiny: the full model takes seconds to build


def test_a_missing_checkpoint_is_refused_before_the_network_is_built(monkeypatch):
    # the full network takes seconds and ~1.2 GB to build: a forgotten ckpt= must say so at once
    import endo3r.options

    def no_build(cfg):
        raise AssertionError("the network was built before the missing ckpt= was reported")

    monkeypatch.setattr(endo3r.options, "Endo3R", no_build)
    with pytest.raises(ValueError, match=r"prog: ckpt=<file> is required"):
        load_network(ReconstructorOptions(), "prog")


def test_random_weights_follow_the_seed_and_leave_the_callers_generator_alone():
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    default = _params(load_model(_tiny(), "t"))
    assert torch.equal(torch.random.get_rng_state(), state)  # the caller's stream is not reseeded
    assert torch.equal(default, _params(load_model(_tiny(seed=0), "t")))  # the default seed is 0
    assert not torch.equal(default, _params(load_model(_tiny(seed=1), "t")))


def test_the_default_reconstructor_is_the_papers_and_the_flow_argument_overrides_the_option():
    model = load_model(_tiny(), "t")
    rec = build_reconstructor(model, _tiny())
    assert isinstance(rec.policy, Endo3RMemory) and rec.policy.flow_fn.name == "dis"
    assert rec.amp_dtype is None  # fp32
    assert build_reconstructor(model, _tiny(), flow=None).policy.flow_fn is None


def test_compile_and_policy_params_reach_the_reconstructor(monkeypatch):
    model = load_model(_tiny(), "t")
    modes = []
    monkeypatch.setattr(model, "compile_static", modes.append)
    rec = build_reconstructor(model, _tiny(compile="default", policy_params={"temporal_frames": 2}))
    assert modes == ["default"]
    assert rec.policy.params.temporal_frames == 2


def test_devices_this_machine_lacks_are_refused(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert check_device("cuda:1") == torch.device("cuda:1")
    with pytest.raises(ValueError, match=r"device='cuda:2': this machine has 2 CUDA GPU\(s\), cuda:0 \.\. cuda:1"):
        check_device("cuda:2")
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"device='mps': MPS \(Apple GPU\) is not available here"):
        check_device("mps")
    with pytest.raises(ValueError, match="device=None: not a torch device"):
        check_device(None)


def test_the_device_is_checked_before_the_checkpoint_is_read_and_again_for_a_reconstructor(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    # a missing file would be a FileNotFoundError: the device error comes first (a checkpoint can be 2 GB)
    with pytest.raises(ValueError, match="torch sees no CUDA GPU"):
        load_network(ReconstructorOptions(ckpt=str(tmp_path / "missing.pth"), device="cuda"), "t")
    with pytest.raises(ValueError, match="torch sees no CUDA GPU"):
        build_reconstructor(load_model(_tiny(), "t"), _tiny(device="cuda"))


def test_a_checkpoint_fitting_several_configs_takes_the_first_and_a_misfit_names_it(tmp_path):
    from endo3r.model.config import load_model_config

    # The released layout records no config; tiny's shapes also fit tiny160 (another image size): tiny is taken.
    bare = tmp_path / "bare.pth"
    torch.save({"model": load_model(_tiny(), "t").state_dict()}, bare)
    assert load_model_config("tiny").img_size != load_model_config("tiny160").img_size
    assert load_model(ReconstructorOptions(ckpt=str(bare)), "t").cfg.img_size == load_model_config("tiny").img_size
    narrow = tmp_path / "narrow.yaml"
    narrow.write_text((REPO / "configs/model/tiny.yaml").read_text().replace("dec_embed_dim: 48", "dec_embed_dim: 32"))
    with pytest.raises(ValueError, match=r"so they would stay random; pass model=tiny$"):
        load_model(ReconstructorOptions(ckpt=str(bare), model=str(narrow)), "t")


# --- train: composing the config ------------------------------------------------------------------------------------


@pytest.fixture
def train_dir(tmp_path):
    """A configs/train folder holding the real default.yaml and a `debug` recipe."""
    folder = tmp_path / "train"
    folder.mkdir()
    shutil.copy(REPO / "configs" / "train" / "default.yaml", folder / "default.yaml")
    (folder / "debug.yaml").write_text("model: tiny\ntrainer:\n  max_steps: 7\n")
    return folder


def test_the_schema_defaults_are_the_shipped_default_yaml(monkeypatch):
    # `--help` falls back on the schema's defaults when the command line does not compose: they must be the values
    # a run gets, and a library user's bare DataConfig() / OptimConfig() gets the shipped recipe.
    monkeypatch.delenv("ENDO3R_CACHE", raising=False)
    shipped, schema = dataclasses.asdict(compose([])), dataclasses.asdict(TrainConfig())
    for section in ("trainer", "optim", "loss", "data"):
        assert shipped[section] == schema[section], section
    for key in ("mix", "model", "exp", "init_ckpt", "cache_root", "configs_dir", "seed", "model_overrides"):
        assert shipped[key] == schema[key], key
    assert schema["run_dir"] == "runs/${mix}/${exp}" and shipped["run_dir"] == "runs/synthetic/default"


def test_recipe_files_that_are_not_a_mapping_are_refused_and_an_empty_one_adds_nothing(train_dir):
    (train_dir / "listed.yaml").write_text("- model: tiny\n")
    with pytest.raises(ValueError, match=r"listed\.yaml: expected a mapping at the top level, got list"):
        compose(["exp=listed"], train_dir=train_dir)
    (train_dir / "empty.yaml").write_text("# nothing yet\n")
    cfg = compose(["exp=empty"], train_dir=train_dir)
    assert cfg.exp == "empty" and dataclasses.replace(cfg, exp="default", run_dir="") == dataclasses.replace(
        compose([], train_dir=train_dir), run_dir=""
    )


def test_a_folder_without_default_yaml_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"training config .*default\.yaml does not exist"):
        compose(["exp=debug"], train_dir=tmp_path)


def test_the_exp_named_in_default_yaml_picks_the_recipe(train_dir):
    text = (train_dir / "default.yaml").read_text().replace("exp: default ", "exp: debug   ")
    (train_dir / "default.yaml").write_text(text)
    cfg = compose([], train_dir=train_dir)
    assert (cfg.exp, cfg.model, cfg.trainer.max_steps) == ("debug", "tiny", 7)


def test_the_accelerator_is_read_whatever_its_case():
    full = {"enc_embed_dim": VIT_L_DIM}
    for asked in ("AUTO", "Auto"):
        with pytest.raises(ValueError, match="found no GPU"):
            check_model_fits_accelerator(compose([f"trainer.accelerator={asked}"]), full, found="cpu")


def test_a_boolean_max_steps_is_refused():
    # True is an int in Python: a run of one step that says nothing about it
    with pytest.raises(ValueError, match=r"trainer\.max_steps must be a positive number of optimiser steps .*got True"):
        check_trainer(TrainerConfig(max_steps=True))


def test_help_shows_the_composed_values_as_yaml_and_the_sections_below():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["--help", "exp=debug"]) == 0
    lines = out.getvalue().splitlines()
    for line in (
        "  init_ckpt: str | None = null",  # YAML's null, not Python's None
        "  trainer: TrainerConfig = (see below)",  # a section is listed key by key below, not as one dict
        "  trainer.enable_progress_bar: bool = true",
        "  model: str = tiny",  # debug.yaml's values
    ):
        assert line in lines, line


# --- train: checkpoints and the run folder --------------------------------------------------------------------------


class Opaque:
    """An object a weights-only load refuses (a pickle could run any code)."""


def _ckpt(path: Path, step, **extra) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"global_step": step, "state_dict": {}, **extra}, path)
    return path


def test_checkpoint_step_reads_only_plain_checkpoints_with_an_integer_step(tmp_path):
    assert checkpoint_step(_ckpt(tmp_path / "a.ckpt", 12)) == 12
    with pytest.raises(ValueError, match=r"integer 'global_step', it records none"):
        checkpoint_step(_ckpt(tmp_path / "b.ckpt", "12"))
    with pytest.raises(ValueError, match="cannot read it as a Lightning checkpoint"):
        checkpoint_step(_ckpt(tmp_path / "c.ckpt", 3, extra=Opaque()))


def _age(path: Path, seconds: float) -> None:
    os.utime(path, (path.stat().st_atime, path.stat().st_mtime - seconds))


def test_a_tie_of_steps_goes_by_kind_before_age(tmp_path):
    run_dir = tmp_path / "run"
    last = _ckpt(run_dir / "checkpoints" / "last.ckpt", 5)
    periodic = _ckpt(run_dir / "checkpoints" / "epoch=0-step=5.ckpt", 5)
    hpc = _ckpt(run_dir / "hpc_ckpt_1.ckpt", 5)
    _age(last, 100)  # last.ckpt is the oldest and still wins: saved at a batch end
    assert resume_checkpoint(run_dir) == (last, 5)
    last.unlink()
    _age(periodic, 100)  # the periodic file over the signal handler's, however new that is
    assert resume_checkpoint(run_dir) == (periodic, 5)
    _ckpt(run_dir / "hpc_ckpt_2.ckpt", 6)  # a higher step beats any kind
    assert resume_checkpoint(run_dir) == (run_dir / "hpc_ckpt_2.ckpt", 6)
    assert hpc.is_file()


def test_save_config_compares_only_when_resuming(tmp_path):
    (tmp_path / "config.yaml").write_text("seed: 1\n")
    assert save_config(tmp_path, {"seed": 2}, resuming=False) == []  # a fresh run's leftover file: replaced
    assert (tmp_path / "config.yaml").read_text() == "seed: 2\n"
    assert save_config(tmp_path, {"seed": 3}, resuming=True) == ["seed: 2 -> 3"]


# --- train: what run() hands Lightning --------------------------------------------------------------------------------


@pytest.fixture
def fake_fit(monkeypatch):
    """`run` with the data module, the Lightning module and the Trainer replaced by recorders (no data, no fit)."""
    seen: dict = {}

    class DataModule:
        val_names: list = []
        sources: list = []

        def __init__(self, *args):
            seen["data"] = args

        def setup(self, stage):
            pass

    class LitModule:
        """What run() asks of the module before the fit: the init load and, on a resume, its network's weights."""

        net = torch.nn.Identity()  # no weights, as the checkpoints of _ckpt hold

        def load_init(self):
            seen["init_loaded"] = True

    def lit_module(**kw):
        seen["module"] = kw
        return LitModule()

    class Trainer:
        is_global_zero = False

        def __init__(self, **kw):
            seen["trainer"] = kw

        def fit(self, module, datamodule=None, ckpt_path=None):
            seen["ckpt_path"] = ckpt_path

    monkeypatch.setattr("endo3r.training.data.Endo3RDataModule", DataModule)
    monkeypatch.setattr("endo3r.training.module.Endo3RLitModule", lit_module)
    monkeypatch.setattr("lightning.Trainer", Trainer)
    state = torch.random.get_rng_state(), np.random.get_state(), random.getstate()
    yield seen
    torch.random.set_rng_state(state[0])  # run() seeds every generator: leave them as the next test expects
    np.random.set_state(state[1])
    random.setstate(state[2])


def _tiny_cfg(tmp_path, *extra: str) -> TrainConfig:
    base = [f"run_dir={tmp_path / 'run'}", f"cache_root={tmp_path / 'cache'}", "model=tiny"]
    return compose([*base, "trainer.accelerator=cpu", "trainer.enable_progress_bar=false", *extra])


def test_run_hands_the_trainer_section_seed_and_model_overrides_on(fake_fit, tmp_path):
    cfg = _tiny_cfg(
        tmp_path,
        "seed=7",
        "model_overrides=[mem_dropout=0.3]",
        "trainer.gradient_clip_val=0.5",
        "trainer.accumulate_grad_batches=3",
        "trainer.checkpoint_every_n_steps=5",
        "trainer.precision=bf16-mixed",
    )
    run(cfg)
    assert torch.initial_seed() == 7
    t = fake_fit["trainer"]
    assert (t["gradient_clip_val"], t["accumulate_grad_batches"], t["precision"]) == (0.5, 3, "bf16-mixed")
    assert t["max_steps"] == cfg.trainer.max_steps
    assert t["callbacks"][0]._every_n_train_steps == 5  # the run's checkpoint callback comes first
    assert fake_fit["module"]["model_cfg"]["mem_dropout"] == 0.3
    assert fake_fit["ckpt_path"] is None  # nothing to resume


def test_run_resumes_from_the_chosen_checkpoints_path(fake_fit, tmp_path):
    run_dir = tmp_path / "run"
    _ckpt(run_dir / "checkpoints" / "last.ckpt", 2)
    hpc = _ckpt(run_dir / "hpc_ckpt_1.ckpt", 3)  # Lightning's ckpt_path="last" would not see this one
    run(_tiny_cfg(tmp_path))
    assert fake_fit["ckpt_path"] == str(hpc)


def test_run_refuses_a_bad_trainer_section_itself(fake_fit, tmp_path):
    cfg = dataclasses.replace(_tiny_cfg(tmp_path), trainer=TrainerConfig(max_steps=0))
    with pytest.raises(ValueError, match="trainer.max_steps must be a positive"):
        run(cfg)
    assert "trainer" not in fake_fit


def test_an_init_ckpt_under_home_is_found(fake_fit, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    torch.save({"model": {}}, tmp_path / "init.pth")
    run(_tiny_cfg(tmp_path, "init_ckpt=~/init.pth"))
    assert fake_fit["module"]["init_ckpt"] == "~/init.pth"


def test_a_sigterm_stop_exits_143_for_the_job_chain(monkeypatch, tmp_path):
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    def stopped(cfg):
        raise SIGTERMException

    monkeypatch.setattr(train, "run", stopped)
    assert main(["model=tiny", f"run_dir={tmp_path / 'run'}"]) == 143


def test_ctrl_c_says_where_training_stopped_and_how_to_resume(fake_fit, tmp_path, monkeypatch, caplog):
    # Lightning answers Ctrl-C with a checkpoint and sys.exit(1); the run's own line says what to do next
    class Interrupted:
        is_global_zero, interrupted, global_step = True, True, 3

        def __init__(self, **kw):
            pass

        def fit(self, module, datamodule=None, ckpt_path=None):
            raise SystemExit(1)

    monkeypatch.setattr("lightning.Trainer", Interrupted)
    with caplog.at_level("WARNING", logger="endo3r.training.train"), pytest.raises(SystemExit):
        run(_tiny_cfg(tmp_path))
    (line,) = [r.getMessage() for r in caplog.records if "interrupted" in r.getMessage()]
    assert line.startswith("interrupted at step 3 (checkpoint ") and "rerun the same command to resume" in line


def test_lightnings_cloud_service_tips_are_dropped_and_its_other_lines_kept(caplog):
    from lightning.pytorch.utilities.rank_zero import rank_zero_info

    train._quiet_lightning_tips()
    train._quiet_lightning_tips()  # once per process: a second call adds no second filter
    target = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    assert sum(isinstance(f, train._NoTips) for f in target.filters) == 1
    with caplog.at_level(logging.INFO):
        rank_zero_info("💡 Tip: For seamless cloud logging, try installing litlogger")
        rank_zero_info("GPU available: False")
    assert [r.getMessage() for r in caplog.records] == ["GPU available: False"]


def test_clips_of_another_size_than_the_models_img_size_are_refused():
    # reconstruct / eval resize every input to img_size: training at another size would not be what they run
    from endo3r.training.data import PackSource
    from endo3r.training.train import check_clip_size

    source = PackSource("videos", 1.0, ["a.tar"], [], {"a.tar": 1}, size_hw=(256, 320))
    with pytest.raises(ValueError, match=r"dataset videos: its clips are 320x256 .* has img_size \[64, 80\]"):
        check_clip_size([source], {"img_size": [64, 80]}, "tiny")
    check_clip_size([source], {"img_size": [256, 320]}, "full")  # the same size: fine
    check_clip_size([PackSource("old", 1.0, ["a.tar"], [], {"a.tar": 1})], {"img_size": [64, 80]}, "tiny")
