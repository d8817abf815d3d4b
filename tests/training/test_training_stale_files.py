"""Files a kill leaves in a run folder: a `*.ckpt.partial` of a RunCheckpoint save (SIGKILL mid-write) is removed
when the next fit starts (before, it stayed forever: no later save of another step overwrites it), and a SLURM
`hpc_ckpt_N.ckpt` that Lightning was writing in place is skipped at resume with a line naming it and what the run
resumes from instead."""

from __future__ import annotations

import io
import logging
import os
import time
from types import SimpleNamespace

import pytest
import torch

from endo3r.training.callbacks import PARTIAL_SUFFIX, STALE_PARTIAL_S, RunCheckpoint
from endo3r.training.train import resume_checkpoint


def _age(path, seconds: float) -> None:
    """Make `path` (a link itself, not its target) last changed `seconds` ago."""
    t = time.time() - seconds
    os.utime(path, (t, t), follow_symlinks=False)


def _trainer(rank: int):
    return SimpleNamespace(is_global_zero=rank == 0, strategy=SimpleNamespace(broadcast=lambda x: x))


def test_a_fit_start_on_rank_0_removes_only_the_stale_partials_of_its_own_folder(tmp_path, caplog):
    run_dir = tmp_path / "run"
    folder = run_dir / "checkpoints"
    folder.mkdir(parents=True)
    whole = folder / "epoch=0-step=4.ckpt"
    whole.write_bytes(b"step 4")
    cut = folder / ("epoch=0-step=5.ckpt" + PARTIAL_SUFFIX)  # a periodic save killed mid-write
    cut_bytes = b"PK\x03\x04 cut"
    cut.write_bytes(cut_bytes)
    link = folder / ("last.ckpt" + PARTIAL_SUFFIX)  # save_last="link": killed between the link and its rename
    os.symlink(whole.name, link)
    writing = folder / ("epoch=0-step=6.ckpt" + PARTIAL_SUFFIX)  # another launch's save in progress
    writing.write_bytes(b"PK\x03\x04 being written")
    (folder / "dir.ckpt.partial").mkdir()
    others = [folder / "notes.partial", run_dir / ("hpc_ckpt_1.ckpt" + PARTIAL_SUFFIX)]  # not ours / not here
    for p in others:
        p.write_bytes(b"keep")
    for p in [cut, link, folder / "dir.ckpt.partial", *others]:
        _age(p, 10 * STALE_PARTIAL_S)
    _age(writing, STALE_PARTIAL_S / 10)
    everything = sorted(p.relative_to(run_dir) for p in run_dir.rglob("*"))

    cb = RunCheckpoint(dirpath=str(folder), save_last=True)
    cb.setup(_trainer(rank=1), None, "fit")  # only rank 0 removes anything
    cb.setup(_trainer(rank=0), None, "validate")  # no save follows
    assert sorted(p.relative_to(run_dir) for p in run_dir.rglob("*")) == everything

    with caplog.at_level(logging.WARNING, logger="endo3r.training.callbacks"):
        cb.setup(_trainer(rank=0), None, "fit")
    gone = {cut.relative_to(run_dir), link.relative_to(run_dir)}
    assert sorted(p.relative_to(run_dir) for p in run_dir.rglob("*")) == sorted(set(everything) - gone)
    assert whole.read_bytes() == b"step 4"  # the link went, not what it points to
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("removed ")]
    assert len(lines) == 2 and all("a checkpoint write cut short by a kill" in line for line in lines)
    assert str(cut) in lines[0] and f"({len(cut_bytes)} bytes)" in lines[0] and str(link) in lines[1]


def _checkpoint_bytes(step: int) -> bytes:
    buf = io.BytesIO()
    state = {0: {"exp_avg": torch.zeros(256), "exp_avg_sq": torch.ones(256)}}
    torch.save(
        {"global_step": step, "state_dict": {"net.w": torch.ones(256)}, "optimizer_states": [{"state": state}]}, buf
    )
    return buf.getvalue()


@pytest.mark.parametrize("keep", [0.1, 0.5, 0.99])
def test_a_cut_short_hpc_checkpoint_is_skipped_with_a_line_naming_it_and_the_one_resumed(tmp_path, caplog, keep):
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    last = run_dir / "checkpoints" / "last.ckpt"
    last.write_bytes(_checkpoint_bytes(4))
    full = _checkpoint_bytes(6)  # the requeue signal came two steps later; the job's end cut its write short
    hpc = run_dir / "hpc_ckpt_1.ckpt"
    hpc.write_bytes(full[: int(len(full) * keep)])
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="endo3r.training.train"):
        assert resume_checkpoint(run_dir) == (last, 4)
    messages = [r.getMessage() for r in caplog.records]
    (skip,) = [m for m in messages if m.startswith("skipping")]
    assert skip.startswith(f"skipping SLURM checkpoint {hpc} ({hpc.stat().st_size} bytes): it cannot be read (")
    assert "cut short by a kill while Lightning wrote it on the requeue signal" in skip and "delete it" in skip
    assert "re-download" not in skip  # the advice for a downloaded file, not for this one
    (chosen,) = [m for m in messages if m.startswith("resume checkpoint")]
    assert chosen == f"resume checkpoint: {last} at step 4; skipped the unreadable hpc_ckpt_1.ckpt"
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="endo3r.training.train"):
        assert resume_checkpoint(run_dir, announce=False) == (last, 4)  # the look ahead says nothing
    assert caplog.records == []


def test_the_cut_short_hpc_line_and_the_choice_are_logged_on_global_rank_0_only(tmp_path, caplog, monkeypatch):
    from lightning.pytorch.utilities import rank_zero_only

    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    last = run_dir / "checkpoints" / "last.ckpt"
    last.write_bytes(_checkpoint_bytes(4))
    (run_dir / "hpc_ckpt_1.ckpt").write_bytes(_checkpoint_bytes(6)[:300])
    for rank, lines in [(1, 0), (0, 2)]:  # every DDP rank picks the file; one says so
        monkeypatch.setattr(rank_zero_only, "rank", rank)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="endo3r.training.train"):
            assert resume_checkpoint(run_dir) == (last, 4)
        assert len(caplog.records) == lines, (rank, [r.getMessage() for r in caplog.records])
