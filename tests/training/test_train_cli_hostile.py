"""The train command line under hostile input: `trainer:` values Lightning refuses are refused by the config check
with the key named (before: `trainer.devices=0` ended in Lightning's MisconfigurationException traceback), what
the check misses is one line, and Ctrl-C exits 130 like prepare and eval (before: Lightning's 1)."""

from __future__ import annotations

import dataclasses
import re

import pytest

from endo3r.training import train
from endo3r.training.train import INTERRUPTED_STATUS, TrainerConfig, check_trainer, main


def _check(**kw) -> None:
    check_trainer(TrainerConfig(**kw))


@pytest.mark.parametrize(
    "devices, accelerator",
    [("auto", "cpu"), (2, "cpu"), ("2", "cpu"), (-1, "gpu"), ([0, 1], "gpu"), ("0,1", "gpu"), ("1", "cuda")],
)
def test_the_devices_lightning_takes_pass_the_check(devices, accelerator):
    _check(devices=devices, accelerator=accelerator)


@pytest.mark.parametrize(
    "devices, accelerator, expected",
    [
        (0, "cpu", "on the CPU a positive number of processes"),
        ("0", "cpu", "on the CPU"),
        (-1, "cpu", "on the CPU"),  # every GPU means nothing on the CPU
        ([0], "cpu", "on the CPU"),
        (0, "gpu", "GPU ids such as"),
        ([], "gpu", "GPU ids such as"),
        (-2, "gpu", "GPU ids such as"),
        ([0, 0], "gpu", "GPU ids such as"),
        ("one", "gpu", "GPU ids such as"),
        (True, "gpu", "GPU ids such as"),
    ],
)
def test_devices_lightning_refuses_are_refused_naming_the_key(devices, accelerator, expected):
    with pytest.raises(
        ValueError, match=rf"config key trainer\.devices: {re.escape(repr(devices))} is not a valid value.*{expected}"
    ):
        _check(devices=devices, accelerator=accelerator)


def test_auto_resolves_the_accelerator_before_judging_gpu_ids(monkeypatch):
    monkeypatch.setattr(train, "accelerator_found", lambda: "cpu")
    with pytest.raises(ValueError, match="on the CPU"):
        _check(devices=[0, 1], accelerator="auto")
    monkeypatch.setattr(train, "accelerator_found", lambda: "gpu")
    _check(devices=[0, 1], accelerator="auto")


@pytest.mark.parametrize(
    "key, value",
    [
        ("num_nodes", 0),
        ("accumulate_grad_batches", 0),
        ("log_every_n_steps", 0),
        ("val_check_interval", 0.5),
        ("checkpoint_every_n_steps", 0),
        ("num_sanity_val_steps", -2),
        ("gradient_clip_val", -1.0),
    ],
)
def test_counts_and_the_clip_norm_out_of_range_are_refused_naming_the_key(key, value):
    with pytest.raises(ValueError, match=rf"config key trainer\.{key} must be .*got {re.escape(repr(value))}"):
        _check(**{key: value})


def test_the_command_line_refuses_devices_0_in_one_line(tmp_path, capsys):
    args = ["model=tiny", "trainer.accelerator=cpu", "trainer.devices=0", f"run_dir={tmp_path / 'run'}"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("endo3r.training.train: error: config key trainer.devices: 0 is not a valid value")
        and err.count("\n") == 1
    )
    assert not (tmp_path / "run").exists()


def test_a_lightning_misconfiguration_the_check_misses_is_one_line(tmp_path, capsys, monkeypatch):
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    def refused(cfg):
        raise MisconfigurationException("You requested gpu: [7]\n But your machine only has: [0]")

    monkeypatch.setattr(train, "run", refused)
    assert main(["model=tiny", f"run_dir={tmp_path / 'run'}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(
        "endo3r.training.train: error: Lightning refused the trainer settings (trainer.* keys): You requested gpu: [7]"
    )


class _Trainer:
    """What `_fit` reads of a Lightning Trainer whose fit ended with `exit`."""

    is_global_zero, global_step = True, 3

    def __init__(self, exit: BaseException, interrupted: bool):
        self.exit, self.interrupted = exit, interrupted

    def fit(self, module, datamodule=None, ckpt_path=None):
        raise self.exit


def _fit_ending(monkeypatch, exit: BaseException, interrupted: bool) -> None:
    ckpt = dataclasses.make_dataclass("Ckpt", [("last_model_path", str)])("runs/x/checkpoints/last.ckpt")
    monkeypatch.setattr(train, "run", lambda cfg: train._fit(_Trainer(exit, interrupted), None, None, None, ckpt))


def test_ctrl_c_in_training_exits_130_after_the_resume_line(tmp_path, monkeypatch, caplog):
    # Lightning answers Ctrl-C with a checkpoint and sys.exit(1), which read as a failure to a job chain
    _fit_ending(monkeypatch, SystemExit(1), interrupted=True)
    with caplog.at_level("WARNING", logger="endo3r.training.train"):
        assert main(["model=tiny", f"run_dir={tmp_path / 'run'}"]) == INTERRUPTED_STATUS == 130
    assert any(r.getMessage().startswith("interrupted at step 3") for r in caplog.records)


def test_sigterm_in_training_still_exits_143(tmp_path, monkeypatch):
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    _fit_ending(monkeypatch, SIGTERMException(), interrupted=True)
    assert main(["model=tiny", f"run_dir={tmp_path / 'run'}"]) == 143


def test_an_exit_that_is_no_interrupt_keeps_its_status(tmp_path, monkeypatch):
    _fit_ending(monkeypatch, SystemExit(3), interrupted=False)
    with pytest.raises(SystemExit) as stopped:
        main(["model=tiny", f"run_dir={tmp_path / 'run'}"])
    assert stopped.value.code == 3


def test_ctrl_c_before_training_starts_is_one_line_and_130(tmp_path, monkeypatch, capsys):
    def setup_interrupted(cfg):
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "run", setup_interrupted)
    assert main(["model=tiny", f"run_dir={tmp_path / 'run'}"]) == 130
    assert capsys.readouterr().err == (
        "interrupted before training started (nothing was saved); rerun the same command to go on\n"
    )
