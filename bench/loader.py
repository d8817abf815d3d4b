"""Training data-loader benchmark: clips/s the `pack` shards deliver per DataLoader worker count (one JSON line).

Usage: .venv/bin/python bench/loader.py [--frames N] [--batches B] [--workers 0,1,2] [--cache DIR]
Writes bench/results/loader.json.

A GPU trains only as fast as the loader feeds it: each training batch is `data.batch_size` clips of
`stages.pack.params.clip_len` frames, decoded from webdataset shards (PNG images, float16 depth / flow / masks),
converted to the training contract, optionally reversed, and collated. This prepares the real `synthetic` mix at
its default working resolution (two sequences of `--frames` frames, into `--cache` or a temporary folder; a cached
rerun costs seconds) and times the real `Endo3RDataModule` train loader for each worker count: the first batch
(worker start-up and shard opening) separately, then `--batches` batches in steady state.

Read `clips_per_s` against a training step: with batch size b and a step of s seconds, the loader keeps up when
clips_per_s >= b / s. `cpu_s_per_clip` (the main process's CPU time per clip at 0 workers) is what one worker core
costs per clip; the machine is shared, so wall rates at >0 workers depend on everyone else's load (`loadavg`).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch
from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)
from _synthetic_mix import REPO, prepare_synthetic
from tqdm import tqdm

from endo3r.training.data import DataConfig, Endo3RDataModule


def _batch_bytes(batch) -> int:
    if isinstance(batch, torch.Tensor):
        return batch.numel() * batch.element_size()
    if isinstance(batch, dict):
        return sum(_batch_bytes(v) for v in batch.values())
    if isinstance(batch, list | tuple):
        return sum(_batch_bytes(v) for v in batch)
    return 0


def time_loader(cache: Path, overrides: list[str], workers: int, batches: int, batch_size: int) -> dict:
    """Steady-state clips/s of the training loader with `workers` DataLoader workers."""
    cfg = DataConfig(
        batch_size=batch_size,
        num_workers=workers,
        samples_per_epoch=batch_size * (batches + 1),
        shuffle_buffer=16,
        val_sequences=0,
        prepare_overrides=overrides,
        reverse_prob=0.5,
    )
    dm = Endo3RDataModule("synthetic", str(cache), cfg, configs_dir=REPO / "configs", rank=0)
    t0 = time.perf_counter()
    it = iter(dm.train_dataloader())
    first = next(it)
    first_s = time.perf_counter() - t0
    frames = int(first["rgb"].shape[1])  # (B, T, 3, H, W)
    nbytes = _batch_bytes(first)
    c0, w0 = time.process_time(), time.perf_counter()
    done = 0
    for _ in tqdm(range(batches), desc=f"workers={workers}", leave=False):
        try:
            next(it)
        except StopIteration:
            break
        done += 1
    wall = time.perf_counter() - w0
    cpu = time.process_time() - c0
    del it
    clips = done * batch_size
    return {
        "workers": workers,
        "first_batch_s": round(first_s, 3),
        "batches": done,
        "clips_per_s": round(clips / wall, 2) if wall > 0 else None,
        "frames_per_s": round(clips * frames / wall, 1) if wall > 0 else None,
        "main_cpu_s_per_clip": round(cpu / clips, 4) if clips else None,
        "mb_per_clip": round(nbytes / batch_size / 2**20, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=24, help="frames per synthetic sequence to prepare")
    ap.add_argument("--batches", type=int, default=30, help="steady-state batches timed per worker count")
    ap.add_argument("--batch-size", type=int, default=2, help="clips per batch (data.batch_size)")
    ap.add_argument("--workers", default="0,1,2", help="comma-separated DataLoader worker counts")
    ap.add_argument("--cache", type=Path, default=None, help="cache root to prepare into / reuse (default: a temp dir)")
    ap.add_argument("--out", default="loader.json", help="result file (a name under bench/results/ or a path)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    tmp = None
    cache = args.cache
    if cache is None:
        tmp = tempfile.TemporaryDirectory(prefix="endo3r-bench-loader-")
        cache = Path(tmp.name)
    cache = cache.resolve()
    overrides = prepare_synthetic(cache, args.frames)
    runs = [time_loader(cache, overrides, int(w), args.batches, args.batch_size) for w in args.workers.split(",")]
    by_workers = {r["workers"]: r for r in runs}
    record = {
        "bench": "loader",
        "mix": "synthetic",
        "frames_per_sequence": args.frames,
        "batch_size": args.batch_size,
        "loadavg": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
        "runs": runs,
        "cpu_s_per_clip": by_workers[0]["main_cpu_s_per_clip"] if 0 in by_workers else None,
    }
    path = write_result(record, args.out)
    print(f"bench/loader.py: wrote {path}", file=sys.stderr)
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
