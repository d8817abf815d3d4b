"""NaN / inf in the optimiser state of a checkpoint (finite weights, e.g. an AdamW `exp_avg_sq` that overflowed).

Before: such a file was saved like any other, a rerun resumed it and failed at the first step with a
FloatingPointError (a NaN moment made the weights NaN; the periodic save of that step even wrote them), and the
callback's "a rerun resumes from the newest checkpoint saved before" named no file, while that file was the
poisoned one, so every rerun failed the same way; an inf second moment froze its weights silently. Now no save
writes such a state (the run stops naming the checkpoint a rerun takes), and a resume refuses one (written before
the check, or a SLURM hpc file) naming the files to move away and the checkpoint a rerun then takes.

The save checks run on a one-layer module under the run's own `run_checkpoint` (a full run per case cost seconds);
the resume check runs through `run` itself.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import warnings

import lightning as L
import pytest
import torch
from _train_shards import tiny_overrides
from torch.utils.data import DataLoader

from endo3r.cli import next_command
from endo3r.training.callbacks import PARTIAL_SUFFIX, RunCheckpoint, checkpoint_nonfinite
from endo3r.training.train import check_resume_finite, compose, main, resume_checkpoint, run, run_checkpoint

QUIET = ["trainer.val_check_interval=100", "loss.weights={flow: 0.0, depth: 0.0, conf: 1.0}"]


def _cfg(shards, run_dir, max_steps: int, every: int):
    return compose(
        tiny_overrides(
            shards, run_dir, *QUIET, f"trainer.max_steps={max_steps}", f"trainer.checkpoint_every_n_steps={every}"
        )
    )


def _load(path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _poison_moment(path, value: float) -> str:
    """Set one element of the first parameter's `exp_avg_sq` in a checkpoint file; returns its name."""
    ckpt = _load(path)
    state = ckpt["optimizer_states"][0]["state"]
    param = min(state)
    state[param]["exp_avg_sq"].view(-1)[0] = value
    torch.save(ckpt, path)
    return f"optimizer_states[0].state[{param}].exp_avg_sq"


def test_a_resume_refuses_a_nan_moment_names_the_way_out_and_the_way_out_trains(shards, tmp_path):
    run_dir = tmp_path / "run"
    folder = run_dir / "checkpoints"
    run(_cfg(shards, run_dir, 1, 1))  # one step: what is resumed, not how far, is under test
    last, periodic = folder / "last.ckpt", folder / "epoch=0-step=1.ckpt"
    assert _load(periodic)["global_step"] == 1
    name = _poison_moment(last, float("nan"))
    assert checkpoint_nonfinite(_load(last)) == [name] and checkpoint_nonfinite(_load(periodic)) == []
    before = {p.name: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()}

    with pytest.raises(ValueError) as e:
        run(_cfg(shards, run_dir, 2, 1))
    text = str(e.value)
    assert f"cannot resume {last} (step 1): 1 tensor(s) of its optimiser state (its weights are finite)" in text
    assert name in text and f"Move (or delete) {last} out of {run_dir}" in text
    assert f"a rerun then resumes from {periodic} (step 1)" in text
    assert "init_ckpt=weights.pth" in text and f"{last} weights.pth" in text  # the weights can be kept
    # refused before anything was written: not config.yaml, not provenance.jsonl, no checkpoint
    assert {p.name: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()} == before

    # the way out the message gives trains; a partial a killed save left is swept as the fit starts
    shutil.move(last, tmp_path / "poisoned.ckpt")
    stale = folder / ("epoch=0-step=5.ckpt" + PARTIAL_SUFFIX)  # a step no save of this fit writes
    stale.write_bytes(b"PK\x03\x04 cut short by a kill")
    past = stale.stat().st_mtime - 3600
    os.utime(stale, (past, past))
    assert run(_cfg(shards, run_dir, 2, 1)).global_step == 2
    assert not stale.exists()
    assert _load(last)["global_step"] == 2 and checkpoint_nonfinite(_load(last)) == []


class _Poison(L.Callback):
    """Sets one element of the first parameter's AdamW `exp_avg_sq` to `value` before the batch of `at_step`."""

    def __init__(self, value: float, at_step: int):
        self.value, self.at_step = value, at_step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.at_step:
            (opt,) = trainer.optimizers
            state = next(s for s in opt.state.values() if "exp_avg_sq" in s)
            state["exp_avg_sq"].view(-1)[0] = self.value


class _Tiny(L.LightningModule):
    """One linear layer under AdamW: `RunCheckpoint` sees its weights and moments as a run's (a full run, data
    setup and network included, cost seconds per case here)."""

    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(3, 2)

    def training_step(self, batch, batch_idx):
        return self.layer(batch).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.AdamW(self.parameters(), lr=1e-2)


def _fit(run_dir, max_steps: int, callbacks: list, weights_only: bool = False) -> L.Trainer:
    """Fit `_Tiny` with the run's checkpoint callback (`run_checkpoint`, a file every step)."""
    ckpt = run_checkpoint(run_dir, 1)
    ckpt.save_weights_only = weights_only
    trainer = L.Trainer(
        default_root_dir=str(run_dir),
        max_steps=max_steps,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[ckpt, *callbacks],
    )
    for cb in callbacks:
        if hasattr(cb, "attach"):
            cb.attach(trainer)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Lightning's notes on the tiny loader's workers and size
        trainer.fit(_Tiny(), train_dataloaders=DataLoader(torch.randn(64, 3), batch_size=4))
    return trainer


@pytest.mark.parametrize(
    "value, weights_nan",
    [(float("inf"), False), (float("nan"), True)],  # inf: the weights stay finite, its element is frozen
    ids=["inf-moment", "nan-moment"],
)
def test_a_save_with_a_nonfinite_moment_stops_the_run_and_writes_nothing(tmp_path, caplog, value, weights_nan):
    run_dir = tmp_path / "run"
    folder = run_dir / "checkpoints"
    with caplog.at_level(logging.ERROR, logger="endo3r.training.callbacks"):
        with pytest.raises(FloatingPointError) as e:
            _fit(run_dir, 5, [_Poison(value, at_step=2)])
    text = str(e.value)
    assert f"not saving step 3 to {folder / 'epoch=0-step=3.ckpt'}: the weights or optimiser state hold NaN" in text
    assert f"a rerun resumes from {folder / 'last.ckpt'} (step 2)" in text
    assert ("layer.weight" in text) == weights_nan
    assert "exp_avg_sq" in text
    # the exception's save (last.ckpt) is refused too, and says so with the same file
    (line,) = [r.getMessage() for r in caplog.records if "no checkpoint saved on FloatingPointError" in r.getMessage()]
    assert f"a rerun resumes from {folder / 'last.ckpt'} (step 2)" in line
    # step 2's files are whole and finite, nothing else is there, and a rerun takes them
    files = sorted(p.name for p in folder.iterdir())
    assert files == ["epoch=0-step=2.ckpt", "last.ckpt"]
    for name in files:
        ckpt = _load(folder / name)
        assert ckpt["global_step"] == 2 and checkpoint_nonfinite(ckpt) == []
    chosen = resume_checkpoint(run_dir)
    assert chosen == (folder / "last.ckpt", 2)
    check_resume_finite(run_dir, *chosen)  # does not raise


class _OtherRankPoisoned(L.Callback):
    """Stands in for a DDP rank whose state turned NaN at `at_step` while this one's stays finite: the strategy's
    `reduce_boolean_decision` answers False from then on; every question asked at that step is counted."""

    def __init__(self, at_step: int):
        self.at_step, self.asked = at_step, 0

    def attach(self, trainer: L.Trainer) -> None:
        agree = trainer.strategy.reduce_boolean_decision

        def reduce(decision, all=True):
            if trainer.global_step < self.at_step:
                return agree(decision, all=all)
            self.asked += 1  # on a real DDP run, a question the other ranks never join hangs this one
            return False

        trainer.strategy.reduce_boolean_decision = reduce


def test_a_save_refused_for_another_rank_skips_the_exception_save_so_no_rank_waits_alone(tmp_path, caplog):
    run_dir = tmp_path / "run"
    other = _OtherRankPoisoned(at_step=2)
    with caplog.at_level(logging.ERROR, logger="endo3r.training.callbacks"):
        with pytest.raises(FloatingPointError, match="not saving step 2 .*hold NaN or inf \\(on another rank\\)"):
            _fit(run_dir, 4, [other])
    assert other.asked == 1  # the refusal's own question; on_exception asked none (it hung a DDP rank before)
    (line,) = [r.getMessage() for r in caplog.records if "no checkpoint saved on FloatingPointError" in r.getMessage()]
    assert "the save of step 2 was refused for NaN or inf" in line
    assert f"a rerun resumes from {run_dir / 'checkpoints' / 'last.ckpt'} (step 1)" in line


def test_a_weights_only_save_is_not_refused_for_the_optimiser_state_it_does_not_hold(tmp_path):
    run_dir = tmp_path / "run"
    _fit(run_dir, 3, [_Poison(float("inf"), at_step=1)], weights_only=True)  # inf: the weights stay finite
    for name in ["epoch=0-step=3.ckpt", "last.ckpt"]:
        ckpt = _load(run_dir / "checkpoints" / name)
        assert ckpt["global_step"] == 3 and "optimizer_states" not in ckpt
        assert checkpoint_nonfinite(ckpt) == [] and ckpt["state_dict"]["layer.weight"].isfinite().all()


def _file(path, step: int, weight: float = 1.0, moment: float = 1.0):
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {0: {"step": torch.tensor(3.0), "exp_avg": torch.zeros(4), "exp_avg_sq": torch.full((4,), moment)}}
    ckpt = {
        "global_step": step,
        "state_dict": {"net.w": torch.full((4,), weight)},
        "optimizer_states": [{"state": state, "param_groups": [{"lr": 1e-3, "params": [0]}]}],
    }
    torch.save(ckpt, path)
    return path


def test_every_poisoned_file_above_a_clean_one_is_named_and_weights_give_no_export_hint(tmp_path):
    run_dir = tmp_path / "run"
    ck = run_dir / "checkpoints"
    hpc = _file(run_dir / "hpc_ckpt_1.ckpt", 7, weight=float("inf"))  # Lightning writes these unchecked
    last = _file(ck / "last.ckpt", 6, moment=float("nan"))
    clean = _file(ck / "epoch=0-step=4.ckpt", 4)
    _file(ck / "epoch=0-step=2.ckpt", 2, moment=float("inf"))  # older than the clean one: not named
    chosen = resume_checkpoint(run_dir)
    assert chosen == (hpc, 7)
    with pytest.raises(ValueError) as e:
        check_resume_finite(run_dir, *chosen)
    text = str(e.value)
    assert f"cannot resume {hpc} (step 7): 1 tensor(s) of its weights hold NaN or inf (e.g. net.w)" in text
    assert f"Move (or delete) {hpc}, {last} out of {run_dir}; a rerun then resumes from {clean} (step 4)." in text
    assert "epoch=0-step=2" not in text and "export" not in text  # non-finite weights: nothing to keep

    clean.unlink()
    with pytest.raises(ValueError, match="no other checkpoint there is free of NaN / inf, so a rerun then starts"):
        check_resume_finite(run_dir, *chosen)


def test_a_file_resume_picks_is_checked_with_the_same_loader_legacy_format_and_namespace_alike(tmp_path):
    run_dir = tmp_path / "run"
    path = run_dir / "checkpoints" / "last.ckpt"
    _file(path, 6, moment=float("nan"))
    ckpt = _load(path)
    ckpt["hyper_parameters"] = {"args": argparse.Namespace(model="Endo3R()")}  # as older training files carry
    torch.save(ckpt, path, _use_new_zipfile_serialization=False)  # torch's format before 1.6: no memory map
    with pytest.raises(Exception):  # noqa: B017 - what the check read files with before: refuses this one
        torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    chosen = resume_checkpoint(run_dir)
    assert chosen == (path, 6)
    with pytest.raises(ValueError, match=r"cannot resume .*last\.ckpt \(step 6\): 1 tensor\(s\) of its optimiser"):
        check_resume_finite(run_dir, *chosen)


def _finished(tmp_path, capsys, caplog, **poison) -> tuple[int, str, str]:
    run_dir = tmp_path / "run"
    _file(run_dir / "checkpoints" / "epoch=0-step=4.ckpt", 4)
    _file(run_dir / "checkpoints" / "last.ckpt", 6, **poison)
    with caplog.at_level(logging.WARNING, logger="endo3r.training.train"):
        status = main([f"run_dir={run_dir}", "trainer.max_steps=6"])
    out, err = capsys.readouterr()
    return status, out + err, " ".join(r.getMessage() for r in caplog.records)


def test_a_finished_run_with_nan_weights_says_its_checkpoint_is_unusable_not_nothing_to_do(tmp_path, capsys, caplog):
    status, text, _ = _finished(tmp_path, capsys, caplog, weight=float("nan"))
    ck = tmp_path / "run" / "checkpoints"
    assert status == 2 and "nothing to do" not in text
    assert (
        "the run reached step 6 >= max_steps 6, but its checkpoint is not usable (eval, reconstruct or export" in text
    )
    assert "1 tensor(s) of its weights hold NaN or inf (e.g. net.w)" in text
    assert (
        f"Move (or delete) {ck / 'last.ckpt'} out of" in text and f"from {ck / 'epoch=0-step=4.ckpt'} (step 4)" in text
    )


def test_a_finished_run_with_finite_weights_but_a_nan_moment_is_done_with_a_warning(tmp_path, capsys, caplog):
    status, text, logged = _finished(tmp_path, capsys, caplog, moment=float("nan"))
    assert status == 0 and "the run is already at step 6 >= max_steps 6; nothing to do" in text
    assert "the run's weights are finite (eval, reconstruct and export can use them), but cannot resume" in logged
    assert "its optimiser state (its weights are finite)" in logged and "init_ckpt=weights.pth" in logged


def test_a_fit_outside_run_refuses_nan_weights_at_fit_start_with_the_resume_wording(tmp_path):
    from types import SimpleNamespace

    from endo3r.model.config import load_model_config
    from endo3r.training.module import Endo3RLitModule

    module = Endo3RLitModule(load_model_config("tiny").to_dict(), {}, {})
    module.net.dust3r.patch_embed.proj.weight.data.view(-1)[0] = float("nan")
    module._trainer = SimpleNamespace(ckpt_path=str(tmp_path / "last.ckpt"))  # what Lightning restored from
    with pytest.raises(ValueError) as e:
        module.on_fit_start()
    assert str(e.value).startswith(
        f"cannot resume {tmp_path / 'last.ckpt'}: 1 tensor(s) of its weights hold NaN or inf (e.g. "
        "net.dust3r.patch_embed.proj.weight)"
    )
    assert f"`{next_command('train')}` with the run's arguments then names the checkpoint" in str(e.value)


def test_the_exception_save_after_a_refused_resume_does_not_offer_that_checkpoint(tmp_path, caplog):
    # Lightning calls the callbacks' on_exception for the refusal of on_fit_start: the checkpoint it names must not
    # be the one just refused
    from types import SimpleNamespace

    from endo3r.model.config import load_model_config
    from endo3r.training.module import Endo3RLitModule

    module = Endo3RLitModule(load_model_config("tiny").to_dict(), {}, {})
    module.net.dust3r.patch_embed.proj.weight.data.view(-1)[0] = float("nan")
    poisoned = str(tmp_path / "last.ckpt")
    trainer = SimpleNamespace(ckpt_path=poisoned, lightning_module=module, global_step=4, optimizers=[])
    module._trainer = trainer
    with pytest.raises(ValueError) as e:
        module.on_fit_start()
    with caplog.at_level("ERROR", logger="endo3r.training.callbacks"):
        RunCheckpoint(dirpath=str(tmp_path)).on_exception(trainer, module, e.value)
    assert "no checkpoint saved on ValueError: 1 tensor(s)" in caplog.text
    assert f"a rerun resumes from {poisoned}" not in caplog.text
    assert f"{poisoned}, the checkpoint this launch resumed from, was refused for NaN or inf" in caplog.text
