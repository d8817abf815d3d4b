"""Every checkpoint RunCheckpoint saves (periodic `epoch=E-step=S.ckpt`, last.ckpt, the end-of-training save, the
`save_last="link"` link) is made under a temporary name and renamed into place: before, only the interrupt save
was, and a write cut short by a kill or a full disk left a broken `*.ckpt` that `resume_checkpoint` could pick."""

from __future__ import annotations

import errno
import os
import re
from types import SimpleNamespace

import pytest
import torch
from _train_shards import tiny_overrides
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from test_training_interrupt_save import full_disk

from endo3r.training.callbacks import PARTIAL_SUFFIX, RunCheckpoint
from endo3r.training.train import compose, resume_checkpoint, run

QUIET = ["trainer.val_check_interval=100", "loss.weights={flow: 0.0, depth: 0.0, conf: 1.0}"]
PERIODIC = re.compile(r"epoch=\d+-step=(\d+)\.ckpt")


def _cfg(shards, run_dir, max_steps: int, every: int):
    return compose(
        tiny_overrides(
            shards, run_dir, *QUIET, f"trainer.max_steps={max_steps}", f"trainer.checkpoint_every_n_steps={every}"
        )
    )


def _step(path) -> int:
    return torch.load(path, map_location="cpu", weights_only=True)["global_step"]


def _files(folder) -> dict[str, int]:
    """Every file in the folder with the step it holds (a file that is not a whole checkpoint fails the load)."""
    return {p.name: _step(p) for p in sorted(folder.iterdir())}


def test_periodic_and_end_saves_are_written_under_a_temporary_name_and_give_the_same_files(
    shards, tmp_path, monkeypatch
):
    writes, real = [], TorchCheckpointIO.save_checkpoint

    def recording(self, checkpoint, path, storage_options=None):
        writes.append(os.path.basename(path))
        real(self, checkpoint, path, storage_options)

    monkeypatch.setattr(TorchCheckpointIO, "save_checkpoint", recording)
    run_dir = tmp_path / "run"
    assert run(_cfg(shards, run_dir, 3, 2)).global_step == 3
    files = _files(run_dir / "checkpoints")
    (periodic,) = [n for n in files if n != "last.ckpt"]
    assert PERIODIC.fullmatch(periodic).group(1) == "2" and files == {periodic: 2, "last.ckpt": 3}
    # step 2's periodic file and its last.ckpt, then the end of training's last.ckpt
    last = "last.ckpt" + PARTIAL_SUFFIX
    assert writes == [periodic + PARTIAL_SUFFIX, last, last]


def test_a_periodic_save_cut_short_leaves_the_previous_checkpoints_whole(shards, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    folder = run_dir / "checkpoints"
    run(_cfg(shards, run_dir, 2, 2))
    before = _files(folder)
    assert sorted(before.values()) == [2, 2]

    monkeypatch.setattr(TorchCheckpointIO, "save_checkpoint", full_disk)
    with pytest.raises(OSError, match="No space left"):
        run(_cfg(shards, run_dir, 4, 2))  # the periodic save at step 4 fails, then the exception's save too
    assert _files(folder) == before  # nothing new, not even the temporary, and both old files whole
    assert resume_checkpoint(run_dir) == (folder / "last.ckpt", 2)


def _rank0():
    return SimpleNamespace(is_global_zero=True, strategy=SimpleNamespace(barrier=lambda *a: None))


def test_a_link_whose_copy_fails_leaves_the_previous_last_ckpt(tmp_path, monkeypatch):
    target, last = tmp_path / "epoch=0-step=4.ckpt", tmp_path / "last.ckpt"
    target.write_bytes(b"step 4")
    last.write_bytes(b"step 2")

    def no_links(*a):
        raise OSError(errno.EPERM, "symbolic links not permitted")

    def copy_cut_short(src, dst):
        with open(dst, "wb") as f:
            f.write(b"ste")
        raise OSError(errno.ENOSPC, "No space left on device", dst)

    monkeypatch.setattr(os, "symlink", no_links)
    monkeypatch.setattr("shutil.copy", copy_cut_short)
    with pytest.raises(OSError, match="No space left"):
        RunCheckpoint._link_checkpoint(_rank0(), str(target), str(last))
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name, last.name]
    assert last.read_bytes() == b"step 2"
    monkeypatch.undo()
    RunCheckpoint._link_checkpoint(_rank0(), str(target), str(last))
    assert os.readlink(last) == target.name and last.read_bytes() == b"step 4"


def test_a_folder_that_cannot_take_a_rename_is_refused():
    cb = RunCheckpoint(dirpath="memory://run/checkpoints", save_last=True)
    trainer = SimpleNamespace(is_global_zero=True, strategy=SimpleNamespace(broadcast=lambda x: x))
    with pytest.raises(ValueError, match="dirpath=memory://run/checkpoints: expected a local folder"):
        cb.setup(trainer, None, "validate")
