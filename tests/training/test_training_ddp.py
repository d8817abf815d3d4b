"""DDP data split: per-rank and per-worker training streams, replicated validation, and a 2-process CPU run.

The fast tests build the DataModule with an explicit `rank` (what `trainer.global_rank` gives it under DDP); the
slow one runs the real command line with `trainer.devices=2` over gloo, twice (the second run resumes).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
import torch
from _train_shards import REPO

from endo3r.training.data import DataConfig, Endo3RDataModule, WorkerSeed, clip_id, train_pipeline


def datamodule(shards, rank: int | None, **data) -> Endo3RDataModule:
    cfg = {
        "num_workers": 0,
        "batch_size": 1,
        "samples_per_epoch": 40,
        "shuffle_buffer": 4,
        "prepare_overrides": shards.overrides,
        **data,
    }
    return Endo3RDataModule("two", str(shards.cache), DataConfig(**cfg), shards.configs, rank=rank)


def train_clips(dm: Endo3RDataModule) -> list[str]:
    """Clip ids of one training epoch of `dm`'s loader, in order."""
    return [clip_id(m) for batch in dm.train_dataloader() for m in batch["meta"]]


def all_train_clips(dm: Endo3RDataModule) -> set[str]:
    import webdataset as wds

    dm.setup()
    urls = [u for s in dm.sources for u in s.train_urls]
    return {clip_id(s["meta.json"]) for s in wds.WebDataset(urls, shardshuffle=False, empty_check=False).decode()}


def test_ranks_draw_different_streams_that_together_cover_the_training_clips(shards):
    r0, r1 = train_clips(datamodule(shards, 0)), train_clips(datamodule(shards, 1))
    assert len(r0) == len(r1) == 40  # the same epoch length on every rank: no rank waits at the epoch's end
    assert r0 != r1
    # Independent streams agree at a position about as often as chance (about 0.21 for these mix weights and 3
    # clips per dataset), far from the 1.0 of copied streams.
    same = sum(a == b for a, b in zip(r0, r1, strict=True)) / len(r0)
    assert same < 0.5, same
    everything = all_train_clips(datamodule(shards, 0))
    assert len(everything) == 6 and set(r0) | set(r1) == everything
    # Well mixed: each rank draws both datasets in about the mix proportions (0.75 / 0.25).
    for clips in (r0, r1):
        share = Counter(c.split("/")[0] for c in clips)["synthetic"] / len(clips)
        assert 0.5 < share < 0.95, share


def test_a_rank_reproduces_its_stream_and_the_seed_changes_it(shards):
    assert train_clips(datamodule(shards, 1)) == train_clips(datamodule(shards, 1))
    assert train_clips(datamodule(shards, 1, seed=5)) != train_clips(datamodule(shards, 1))
    # Without a trainer or a rank, the module draws rank 0's stream.
    assert train_clips(datamodule(shards, None)) == train_clips(datamodule(shards, 0))


def test_epoch_and_resume_step_reseed_the_stream(shards):
    dm = datamodule(shards, 0)
    dm.setup()
    pipe = train_pipeline(dm.sources, dm.cfg, rank=0)
    mix = pipe.mix

    def draw() -> list[str]:
        return [clip_id(m) for batch in pipe for m in batch["meta"]]

    first = draw()
    assert draw() == first  # iterating again without set_epoch repeats the epoch
    mix.set_epoch(1)
    assert draw() != first
    mix.set_epoch(0, start_step=17)  # a run resumed at step 17 of epoch 0 does not replay the epoch's start
    assert draw() != first
    mix.set_epoch(0)
    assert draw() == first


def test_workers_of_a_rank_draw_different_streams_and_share_the_epoch(shards):
    dm = datamodule(shards, 0, num_workers=2, samples_per_epoch=21)
    batches = list(dm.train_dataloader())
    assert len(batches) == 21  # 11 + 10 over the two workers, not 2 * ceil(21 / 2)
    # The DataLoader takes batches from its workers in turn: even positions are worker 0, odd ones worker 1.
    clips = [clip_id(b["meta"][0]) for b in batches]
    assert clips[0::2][:10] != clips[1::2]
    assert train_clips(datamodule(shards, 0, num_workers=2, samples_per_epoch=21)) == clips
    assert clips != train_clips(datamodule(shards, 1, num_workers=2, samples_per_epoch=21))


def test_every_rank_validates_on_the_same_held_out_batches(shards):
    def val(rank: int, **data) -> list[list[str]]:
        return [
            [clip_id(m) for b in loader for m in b["meta"]]
            for loader in datamodule(shards, rank, **data).val_dataloader()
        ]

    v0, v1 = val(0, val_batches=2), val(1, val_batches=2)
    assert v0 == v1 and [len(v) for v in v0] == [2, 2]
    assert {c.split("/")[0] for c in v0[0]} == {"synthetic"} and {c.split("/")[0] for c in v0[1]} == {"synthetic_b"}
    # val_batches bounds the batches of all workers together, and the same ones whatever data.num_workers (one
    # held-out shard: a worker without a shard must not take a share of the cap and leave it unused).
    full = val(0, val_batches=0)
    assert [len(v) for v in full] == [3, 3]
    assert val(1, val_batches=2, num_workers=2) == v0
    assert val(1, val_batches=0, num_workers=2) == full


def test_worker_seed_differs_across_ranks_and_reproduces():
    state = (torch.get_rng_state(), np.random.get_state())
    try:

        def draws(rank: int) -> tuple[float, float]:
            torch.manual_seed(1234)  # the DataLoader's worker seed, the same on every rank
            WorkerSeed(rank)(0)
            return float(torch.rand(())), float(np.random.random())

        assert draws(0) == draws(0)
        assert draws(0)[0] != draws(1)[0] and draws(0)[1] != draws(1)[1]
    finally:
        torch.set_rng_state(state[0])
        np.random.set_state(state[1])


def _cli(shards, run_dir, max_steps: int) -> subprocess.CompletedProcess:
    args = [
        "mix=two",
        "exp=ddp",
        "model=tiny",
        f"run_dir={run_dir}",
        f"cache_root={shards.cache}",
        f"configs_dir={shards.configs}",
        "trainer.accelerator=cpu",
        "trainer.devices=2",
        # The network has parameters outside the loss graph (DPT's unused refinenet4 unit, the mask token).
        "trainer.strategy=ddp",
        f"trainer.max_steps={max_steps}",
        "trainer.log_every_n_steps=1",
        "trainer.val_check_interval=2",
        "trainer.checkpoint_every_n_steps=2",
        "trainer.enable_progress_bar=false",
        "optim.warmup_steps=1",
        "data.batch_size=1",
        "data.num_workers=1",
        "data.samples_per_epoch=8",
        "data.shuffle_buffer=8",
        "data.seed=0",
        "data.val_batches=1",
        "data.log_samples=true",
        f"data.prepare_overrides=[{','.join(shards.overrides)}]",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    env.pop("MASTER_PORT", None)  # Lightning picks a free port
    return subprocess.run(
        [sys.executable, "-m", "endo3r.training.train", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=540,
    )


def _records(run_dir, rank: int) -> list[dict]:
    path = run_dir / "samples" / f"rank{rank}.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()]


def _expected_stream(shards, rank: int, start_step: int, n: int) -> list[str]:
    """What rank `rank`'s single DataLoader worker draws in epoch 0 from `start_step`, with the CLI's data config."""
    dm = datamodule(shards, rank, shuffle_buffer=8, seed=0, samples_per_epoch=8)
    dm.setup()
    pipe = train_pipeline(dm.sources, dm.cfg, rank=rank)
    pipe.mix.set_epoch(0, start_step)
    return [clip_id(m) for batch in pipe for m in batch["meta"]][:n]


@pytest.mark.slow
def test_two_process_cpu_ddp_through_the_command_line_trains_checkpoints_and_resumes(shards, tmp_path):
    run_dir = tmp_path / "run"
    first = _cli(shards, run_dir, max_steps=4)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-6000:]
    assert "global step: 4" in first.stdout
    last = run_dir / "checkpoints" / "last.ckpt"
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 4
    assert (run_dir / "logs" / "version_0" / "metrics.csv").is_file()

    train = {r: [rec for rec in _records(run_dir, r) if rec["stage"] == "train"] for r in (0, 1)}
    clips = {r: [c for rec in train[r] for c in rec["clips"]] for r in (0, 1)}
    for r in (0, 1):
        assert [rec["step"] for rec in train[r]] == [0, 1, 2, 3], r
        assert clips[r] == _expected_stream(shards, r, 0, 4), r  # each rank trained on exactly its own stream
    assert clips[0] != clips[1]
    val = {
        r: [(rec["step"], rec["loader"], rec["clips"]) for rec in _records(run_dir, r) if rec["stage"] == "val"]
        for r in (0, 1)
    }
    # Validation ran on both ranks after steps 2 and 4, on the same held-out batch of each dataset.
    assert val[0] == val[1] and [(s, i) for s, i, _ in val[0]] == [(2, 0), (2, 1), (4, 0), (4, 1)]

    second = _cli(shards, run_dir, max_steps=8)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-6000:]
    assert "global step: 8" in second.stdout and "trainer.max_steps: 4 -> 8" in second.stderr  # logged once
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 8
    for r in (0, 1):
        resumed = [rec for rec in _records(run_dir, r) if rec["stage"] == "train"][4:]
        assert [rec["step"] for rec in resumed] == [4, 5, 6, 7], r
        # The resumed epoch is reseeded by the step it restarts from, not a replay of the epoch's first batches.
        expected = _expected_stream(shards, r, 4, 4)
        assert [c for rec in resumed for c in rec["clips"]] == expected != clips[r], r
