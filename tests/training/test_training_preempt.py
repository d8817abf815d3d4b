"""Preemption: real training subprocesses stopped by SIGTERM / SLURM's SIGUSR1 resume from the step they reached.

The slow tests run `python -m endo3r.training.train` on the session's tiny shards, send real signals and rerun the
same command; under a faked SLURM environment (the variables Lightning reads, and an `scontrol` on PATH that only
records its arguments) Lightning's auto-requeue handler writes `hpc_ckpt_1.ckpt` and asks for a requeue.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _train_shards import tiny_overrides

from endo3r.training.train import compose, finished_step, resume_checkpoint

REPO = Path(__file__).resolve().parents[2]

BATCHES_PER_EPOCH = 8  # data.samples_per_epoch / data.batch_size: every signal below lands mid-epoch
SLURM_ENV = {
    "SLURM_NTASKS": "1",
    "SLURM_NTASKS_PER_NODE": "1",
    "SLURM_NNODES": "1",
    "SLURM_JOB_NAME": "endo3r_test",
    "SLURM_JOB_ID": "4242",
    "SLURM_PROCID": "0",
    "SLURM_LOCALID": "0",
    "SLURM_NODEID": "0",
    "SLURM_NODELIST": "localhost",
}


def _save(path: Path, step: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"global_step": step, "state_dict": {}}, path)


def test_resume_picks_the_highest_step_among_last_periodic_and_hpc_checkpoints(tmp_path, caplog):
    run_dir = tmp_path / "run"
    assert resume_checkpoint(run_dir) is None  # nothing yet: a fresh run
    _save(run_dir / "checkpoints" / "last.ckpt", 4)
    _save(run_dir / "checkpoints" / "epoch=0-step=4.ckpt", 4)
    assert resume_checkpoint(run_dir) == (run_dir / "checkpoints" / "last.ckpt", 4)  # a tie goes to last.ckpt
    _save(run_dir / "hpc_ckpt_1.ckpt", 6)
    _save(run_dir / "hpc_ckpt_2.ckpt", 5)  # Lightning would take the highest number; the step decides here
    caplog.clear()  # the calls above log too when an earlier test left the logger at INFO
    with caplog.at_level(logging.INFO, logger="endo3r.training.train"):
        assert resume_checkpoint(run_dir) == (run_dir / "hpc_ckpt_1.ckpt", 6)
    (line,) = [r.getMessage() for r in caplog.records if "resume checkpoint" in r.getMessage()]
    assert "hpc_ckpt_1.ckpt at step 6" in line and "last.ckpt (step 4)" in line and "hpc_ckpt_2.ckpt (step 5)" in line
    _save(run_dir / "checkpoints" / "last.ckpt", 6)
    assert resume_checkpoint(run_dir)[0].name == "last.ckpt"  # same step: the batch-end save over the signal's
    cfg = compose(["model=tiny", f"run_dir={run_dir}", "trainer.max_steps=6"])
    assert finished_step(cfg) == 6
    # a truncated last.ckpt is skipped, with a warning naming it
    (run_dir / "checkpoints" / "last.ckpt").write_bytes(b"PK\x03\x04 truncated")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="endo3r.training.train"):
        assert resume_checkpoint(run_dir) == (run_dir / "hpc_ckpt_1.ckpt", 6)
    assert any("skipping checkpoint" in r.getMessage() and "last.ckpt" in r.getMessage() for r in caplog.records)
    # only unreadable files: an error, never a silent fresh start over the run
    broken = tmp_path / "broken"
    (broken / "checkpoints").mkdir(parents=True)
    (broken / "checkpoints" / "last.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"no readable checkpoint to resume from.*last\.ckpt"):
        resume_checkpoint(broken)


def _command(shards, run_dir: Path, max_steps: int, every: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "endo3r.training.train",
        *tiny_overrides(
            shards,
            run_dir,
            "exp=preempt",
            f"trainer.max_steps={max_steps}",
            f"trainer.checkpoint_every_n_steps={every}",
            "trainer.val_check_interval=1000",  # no validation in these few steps
            f"data.samples_per_epoch={BATCHES_PER_EPOCH}",
            "data.log_samples=true",
        ),
    ]


def _env(tmp_path: Path, slurm: bool) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if slurm:
        bin_dir = tmp_path / "bin"
        bin_dir.mkdir(exist_ok=True)
        fake = bin_dir / "scontrol"
        fake.write_text('#!/bin/sh\necho "$@" >> "$SCONTROL_LOG"\n')
        fake.chmod(0o755)
        env.update(SLURM_ENV, PATH=f"{bin_dir}{os.pathsep}{env['PATH']}", SCONTROL_LOG=str(tmp_path / "scontrol.log"))
    else:
        env = {k: v for k, v in env.items() if not k.startswith("SLURM_")}
    return env


def _start(cmd: list[str], env: dict, log: Path) -> subprocess.Popen:
    with log.open("w") as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=REPO)


def _wait_for(proc: subprocess.Popen, log: Path, text: str, timeout: float = 240.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if text in log.read_text():
            return
        if proc.poll() is not None:
            raise AssertionError(f"training exited ({proc.returncode}) before logging {text!r}:\n{log.read_text()}")
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"no {text!r} within {timeout} s:\n{log.read_text()}")


def _step(path: Path) -> int:
    return torch.load(path, map_location="cpu", weights_only=True)["global_step"]


def _expected_clips(shards, run_dir: Path, epoch: int, start_step: int, n: int) -> list[tuple[str, bool]]:
    """The first `n` training clips of the stream the data docs promise for (epoch, start step), built directly."""
    from endo3r.training.data import Endo3RDataModule, clip_id, train_pipeline

    cfg = compose(_command(shards, run_dir, 1, 1)[3:])
    dm = Endo3RDataModule(cfg.mix, cfg.cache_root, cfg.data, cfg.configs_dir)
    dm.setup("fit")
    dataset = train_pipeline(dm.sources, cfg.data, 0)
    dataset.mix.set_epoch(epoch, start_step)
    clips = [(clip_id(m), bool(m.get("reversed", False))) for batch in dataset for m in batch["meta"]]
    return clips[:n]


def _resumed_clips(run_dir: Path, start_step: int) -> list[tuple[str, bool]]:
    """Clips of the resumed launch, from the samples file (both launches append to it; the second starts at
    `start_step`, the first may have logged its unfinished batch with that step too)."""
    records = [json.loads(line) for line in (run_dir / "samples" / "rank0.jsonl").read_text().splitlines()]
    records = [r for r in records if r["stage"] == "train"]
    restart = max(i for i, r in enumerate(records) if r["step"] == start_step)
    return [(c, rev) for r in records[restart:] for c, rev in zip(r["clips"], r["reversed"])]


@pytest.mark.slow
def test_sigterm_between_periodic_checkpoints_resumes_from_the_step_reached(shards, tmp_path):
    run_dir, log = tmp_path / "run", tmp_path / "first.log"
    cmd = _command(shards, run_dir, max_steps=8, every=3)  # periodic checkpoints at steps 3 and 6
    proc = _start(cmd, _env(tmp_path, slurm=False), log)
    _wait_for(proc, log, "step 4/8")
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 128 + signal.SIGTERM, log.read_text()
    reached = _step(run_dir / "checkpoints" / "last.ckpt")
    assert reached in (4, 5), log.read_text()  # the batch SIGTERM arrived in is finished and saved, not step 3
    assert f"stopped by SIGTERM at step {reached}" in log.read_text()

    second = tmp_path / "second.log"
    proc = _start(cmd, _env(tmp_path, slurm=False), second)
    assert proc.wait(timeout=240) == 0, second.read_text()
    text = second.read_text()
    assert f"resume checkpoint: {run_dir / 'checkpoints' / 'last.ckpt'} at step {reached}" in text
    assert "global step: 8" in text and _step(run_dir / "checkpoints" / "last.ckpt") == 8
    # mid-epoch resume: the stream is the one seeded by (epoch 0, the step the launch started at)
    n = 8 - reached
    assert _resumed_clips(run_dir, reached) == _expected_clips(shards, run_dir, 0, reached, n)


@pytest.mark.slow
def test_slurm_requeue_checkpoint_newer_than_last_ckpt_is_the_one_resumed(shards, tmp_path):
    run_dir, log = tmp_path / "run", tmp_path / "first.log"
    cmd = _command(shards, run_dir, max_steps=7, every=3)  # periodic checkpoints at steps 3 and 6
    env = _env(tmp_path, slurm=True)
    proc = _start(cmd, env, log)
    _wait_for(proc, log, "step 4/7")
    proc.send_signal(signal.SIGUSR1)  # sbatch --signal=SIGUSR1@90: Lightning saves hpc_ckpt_1.ckpt and requeues
    hpc = run_dir / "hpc_ckpt_1.ckpt"
    _wait_for(proc, log, "Requeued SLURM job: 4242")
    proc.kill()  # the job dies before any later checkpoint (e.g. the node is reclaimed)
    proc.wait(timeout=60)
    assert (tmp_path / "scontrol.log").read_text().split() == ["requeue", "4242"]
    hpc_step, last_step = _step(hpc), _step(run_dir / "checkpoints" / "last.ckpt")
    assert last_step == 3 and hpc_step in (4, 5), log.read_text()
    assert resume_checkpoint(run_dir) == (hpc, hpc_step)

    second = tmp_path / "second.log"
    proc = _start(cmd, env, second)  # the requeued job runs the same command
    assert proc.wait(timeout=240) == 0, second.read_text()
    text = second.read_text()
    assert (
        f"resume checkpoint: {hpc} at step {hpc_step}" in text
        and f"Restoring states from the checkpoint path at {hpc}" in text
    )
    assert "global step: 7" in text and _step(run_dir / "checkpoints" / "last.ckpt") == 7
    assert _resumed_clips(run_dir, hpc_step) == _expected_clips(shards, run_dir, 0, hpc_step, 7 - hpc_step)


@pytest.mark.slow
@pytest.mark.parametrize("how", ["killed_after_a_periodic_one", "periodic_at_the_end", "saved_at_the_end"])
def test_resume_from_an_epochs_last_batch_draws_the_next_epochs_stream(shards, tmp_path, how):
    # a checkpoint written on an epoch's last batch (a periodic one, then the job is killed; or a run ending there,
    # its last.ckpt written by the periodic save or by the end-of-training save, then extended) goes on with the
    # next epoch's stream, as an uninterrupted run would
    run_dir, env = tmp_path / "run", _env(tmp_path, slurm=False)
    n, more = BATCHES_PER_EPOCH, BATCHES_PER_EPOCH + 3
    killed = how == "killed_after_a_periodic_one"
    log = tmp_path / "first.log"
    every = 100 if how == "saved_at_the_end" else n
    first = _start(_command(shards, run_dir, max_steps=more if killed else n, every=every), env, log)
    if killed:
        _wait_for(first, log, f"step {n + 1}/{more}")
        first.kill()
        first.wait(timeout=60)
    else:
        assert first.wait(timeout=240) == 0, log.read_text()
    assert _step(run_dir / "checkpoints" / "last.ckpt") == n
    second = _start(_command(shards, run_dir, max_steps=more, every=100), env, tmp_path / "second.log")
    assert second.wait(timeout=240) == 0, (tmp_path / "second.log").read_text()
    resumed = _resumed_clips(run_dir, n)
    assert resumed == _expected_clips(shards, run_dir, 1, n, more - n)
    assert resumed != _expected_clips(shards, run_dir, 0, n, more - n)
