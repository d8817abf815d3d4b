"""The checkpoint saved on an interrupt is last.ckpt alone, written under a temporary name and renamed: before the
fix Lightning wrote the step twice (`epoch=E-step=S.ckpt`, then last.ckpt, the copy deleted afterwards), each
straight to its final name, so a write cut short left a broken `*.ckpt` where `resume_checkpoint` looks."""

from __future__ import annotations

import errno

import pytest
import torch
from _train_shards import tiny_overrides
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from test_training_walkthrough_fixes import _CtrlC

from endo3r.training.callbacks import PARTIAL_SUFFIX
from endo3r.training.train import compose, resume_checkpoint, run

QUIET = [
    "trainer.val_check_interval=100",
    "trainer.checkpoint_every_n_steps=100",
    "loss.weights={flow: 0.0, depth: 0.0, conf: 1.0}",
]


def _cfg(shards, run_dir, max_steps: int):
    return compose(tiny_overrides(shards, run_dir, *QUIET, f"trainer.max_steps={max_steps}"))


def _step(path) -> int:
    return torch.load(path, map_location="cpu", weights_only=True)["global_step"]


def full_disk(self, checkpoint, path, storage_options=None):
    """A `TorchCheckpointIO.save_checkpoint` that fails part-way through its file."""
    with open(path, "wb") as f:
        f.write(b"PK\x03\x04 cut short")
    raise OSError(errno.ENOSPC, "No space left on device", str(path))


def test_an_interrupt_writes_last_ckpt_once_under_a_temporary_name_and_resumes_from_it(shards, tmp_path, monkeypatch):
    writes, real = [], TorchCheckpointIO.save_checkpoint

    def recording(self, checkpoint, path, storage_options=None):
        writes.append(str(path))
        real(self, checkpoint, path, storage_options)

    monkeypatch.setattr(TorchCheckpointIO, "save_checkpoint", recording)
    run_dir = tmp_path / "run"
    last = run_dir / "checkpoints" / "last.ckpt"
    with pytest.raises(SystemExit):
        run(_cfg(shards, run_dir, 4), callbacks=[_CtrlC(2)])
    assert writes == [str(last) + PARTIAL_SUFFIX]  # before: epoch=0-step=2.ckpt, then last.ckpt
    assert sorted(p.name for p in last.parent.iterdir()) == ["last.ckpt"]
    assert resume_checkpoint(run_dir) == (last, 2)
    assert run(_cfg(shards, run_dir, 3)).global_step == 3 and _step(last) == 3


def test_an_interrupt_save_cut_short_leaves_the_previous_last_ckpt_whole(shards, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    last = run_dir / "checkpoints" / "last.ckpt"
    run(_cfg(shards, run_dir, 1))
    assert _step(last) == 1

    monkeypatch.setattr(TorchCheckpointIO, "save_checkpoint", full_disk)
    with pytest.raises(OSError, match="No space left"):
        run(_cfg(shards, run_dir, 4), callbacks=[_CtrlC(3)])
    assert sorted(p.name for p in last.parent.iterdir()) == ["last.ckpt"]  # nor the partial file
    assert _step(last) == 1 and resume_checkpoint(run_dir) == (last, 1)
