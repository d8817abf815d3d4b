"""NaN / inf in the optimiser state of a checkpoint (finite weights, e.g. an AdamW `exp_avg_sq` that overflowed).

Before: such a file was saved like any other, a rerun resumed it and failed at the first step with a
FloatingPointError (a NaN moment made the weights NaN; the periodic save of that step even wrote them), and the
callback's "a rerun resumes from the newest checkpoint saved before" named no file, while that file was the
poisoned one, so every rerun failed the same way; an inf second moment froze its weights silently. Now no save
writes such a state (the run stops naming the checkpoint a rerun takes), and a resume refuses one (written before
the check, or a SLURM hpc file) naming the files to move away and the checkpoint a rerun then takes.
"""

from __future__ import annotations

import logging
import os
import shutil

import lightning as L
import pytest
import torch
from _train_shards import tiny_overrides

from endo3r.training.callbacks import PARTIAL_SUFFIX, checkpoint_nonfinite
from endo3r.training.train import check_resume_finite, compose, resume_checkpoint, run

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
    run(_cfg(shards, run_dir, 2, 2))
    last, periodic = folder / "last.ckpt", folder / "epoch=0-step=2.ckpt"
    assert _load(periodic)["global_step"] == 2
    name = _poison_moment(last, float("nan"))
    assert checkpoint_nonfinite(_load(last)) == [name] and checkpoint_nonfinite(_load(periodic)) == []
    before = {p.name: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()}

    with pytest.raises(ValueError) as e:
        run(_cfg(shards, run_dir, 4, 2))
    text = str(e.value)
    assert f"cannot resume {last} (step 2): 1 tensor(s) of its optimiser state (its weights are finite)" in text
    assert name in text and f"Move (or delete) {last} out of {run_dir}" in text
    assert f"a rerun then resumes from {periodic} (step 2)" in text
    assert "init_ckpt=weights.pth" in text and f"{last} weights.pth" in text  # the weights can be kept
    # refused before anything was written: not config.yaml, not provenance.jsonl, no checkpoint
    assert {p.name: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()} == before

    # the way out the message gives trains; a partial a killed save left is swept as the fit starts
    shutil.move(last, tmp_path / "poisoned.ckpt")
    stale = folder / ("epoch=0-step=3.ckpt" + PARTIAL_SUFFIX)
    stale.write_bytes(b"PK\x03\x04 cut short by a kill")
    past = stale.stat().st_mtime - 3600
    os.utime(stale, (past, past))
    assert run(_cfg(shards, run_dir, 4, 2)).global_step == 4
    assert not stale.exists()
    assert _load(last)["global_step"] == 4 and checkpoint_nonfinite(_load(last)) == []


class _Poison(L.Callback):
    """Sets one element of the first parameter's AdamW `exp_avg_sq` to `value` before the batch of `at_step`."""

    def __init__(self, value: float, at_step: int):
        self.value, self.at_step = value, at_step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.at_step:
            (opt,) = trainer.optimizers
            state = next(s for s in opt.state.values() if "exp_avg_sq" in s)
            state["exp_avg_sq"].view(-1)[0] = self.value


@pytest.mark.parametrize(
    "value, weights_nan",
    [(float("inf"), False), (float("nan"), True)],  # inf: the weights stay finite, its element is frozen
    ids=["inf-moment", "nan-moment"],
)
def test_a_save_with_a_nonfinite_moment_stops_the_run_and_writes_nothing(shards, tmp_path, caplog, value, weights_nan):
    run_dir = tmp_path / "run"
    folder = run_dir / "checkpoints"
    with caplog.at_level(logging.ERROR, logger="endo3r.training.callbacks"):
        with pytest.raises(FloatingPointError) as e:
            run(_cfg(shards, run_dir, 5, 1), callbacks=[_Poison(value, at_step=2)])
    text = str(e.value)
    assert f"not saving step 3 to {folder / 'epoch=0-step=3.ckpt'}: the weights or optimiser state hold NaN" in text
    assert f"a rerun resumes from {folder / 'last.ckpt'} (step 2)" in text
    assert ("net.dust3r.patch_embed.proj.weight" in text) == weights_nan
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
