"""Training-step benchmark: seconds per optimiser step and peak memory of the real training run (one JSON line).

Usage:
    .venv/bin/python bench/train_step.py --device cuda --model full --precision bf16-mixed   # what gpu.sh runs
    .venv/bin/python bench/train_step.py --device cpu --model tiny --size 80x64 --steps 6    # CPU dry run

Runs `endo3r.training.train.run`, the same code path as `make train`, on the real `synthetic` mix prepared at its
default settings into `--cache` (or a temporary folder): the default recipe (configs/train/default.yaml: batch 2,
clips of the mix's `clip_len` 8 at 320x256, all three loss terms, AdamW, gradient clipping, the DataLoader workers),
with checkpoints and validation pushed past the end so only training steps are timed. A callback times every
optimiser step (CUDA synchronised at both ends); the first `--warmup` steps (allocator, cuDNN autotuning, worker
start-up) are left out of `step_s_*`. Reports the median / mean step time, clips/s, peak GPU memory
(`torch.cuda.max_memory_allocated`) and the loss of the first and last step (finite: the step really trains).
A failure anywhere (preparing the mix, composing the config, out of memory in a step) is recorded in the JSON with
its message instead of a traceback alone, and so is SIGTERM (bench/gpu.sh's `timeout`): the steps timed until then
are reported.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import traceback
from pathlib import Path

import lightning as L
import torch
from _results import install_stop_handler, write_result  # noqa: E402  (bench/ is on sys.path when a script runs)
from _synthetic_mix import REPO, prepare_synthetic


class StepTimer(L.Callback):
    """Wall seconds of every training batch, synchronised with the device, and the loss it returned."""

    def __init__(self, device: str):
        self.cuda = device == "cuda"
        self.times: list[float] = []
        self.losses: list[float] = []
        self.clip_shape: list[int] | None = None
        """(T, 3, H, W) of a training clip, from the first batch."""
        self._t0 = 0.0

    def _sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if self.clip_shape is None:
            self.clip_shape = list(batch["rgb"].shape[1:])
        self._sync()
        self._t0 = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._sync()
        self.times.append(time.perf_counter() - self._t0)
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        self.losses.append(float(loss.detach()) if torch.is_tensor(loss) else float("nan"))


def _peak_gpu_mib(device: str) -> int | None:
    """Peak allocated GPU memory of this process, or None off CUDA / when CUDA itself is what failed."""
    if device != "cuda":
        return None
    try:
        return round(torch.cuda.max_memory_allocated() / 2**20)
    except Exception:  # noqa: BLE001 - a broken CUDA context must not cost the JSON
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", choices=["cuda", "cpu"])
    ap.add_argument("--model", default="full", help="configs/model/<model>.yaml (tiny for a CPU dry run)")
    ap.add_argument("--precision", default="bf16-mixed", help="trainer.precision")
    ap.add_argument("--steps", type=int, default=25, help="optimiser steps in all")
    ap.add_argument("--warmup", type=int, default=5, help="first steps left out of the step times")
    ap.add_argument("--batch-size", type=int, default=2, help="data.batch_size")
    ap.add_argument("--workers", type=int, default=4, help="data.num_workers")
    ap.add_argument("--frames", type=int, default=24, help="frames per synthetic sequence to prepare")
    ap.add_argument("--size", default="", help="WxH working resolution to prepare at (default: the rectify stage's)")
    ap.add_argument("--cache", type=Path, default=None, help="cache root to prepare into / reuse (default: temp dir)")
    ap.add_argument("--out", default=None, help="result file (default bench/results/train_step_<device>.json)")
    args = ap.parse_args()
    if args.steps <= args.warmup:
        ap.error(f"--steps ({args.steps}) must exceed --warmup ({args.warmup})")
    install_stop_handler("before the last step")
    tmp = tempfile.TemporaryDirectory(prefix="endo3r-bench-train-")
    cache = (args.cache or Path(tmp.name) / "cache").resolve()
    timer = StepTimer(args.device)
    record: dict = {
        "bench": "train_step",
        "device": args.device,
        "model": args.model,
        "precision": args.precision,
        "batch_size": args.batch_size,
        "workers": args.workers,
        "prepare_overrides": None,
    }
    # Everything that can fail is inside the try, so the JSON always comes back with what went wrong.
    try:
        from endo3r.training.train import compose, run

        extra = []
        if args.size:
            w, h = (int(v) for v in args.size.lower().split("x"))
            extra = [f"stages.rectify.params.width={w}", f"stages.rectify.params.height={h}"]
        t0 = time.perf_counter()
        overrides = prepare_synthetic(cache, args.frames, extra)
        record["prepare_overrides"] = overrides
        record["prepare_s"] = round(time.perf_counter() - t0, 2)
        cfg = compose(
            [
                "mix=synthetic",
                f"model={args.model}",
                "exp=bench_train_step",
                f"run_dir={Path(tmp.name) / 'run'}",
                f"cache_root={cache}",
                f"configs_dir={REPO / 'configs'}",
                f"trainer.max_steps={args.steps}",
                f"trainer.precision={args.precision}",
                f"trainer.accelerator={'gpu' if args.device == 'cuda' else 'cpu'}",
                "trainer.devices=1",
                f"trainer.checkpoint_every_n_steps={args.steps + 1}",
                f"trainer.val_check_interval={args.steps + 1}",
                "trainer.enable_progress_bar=false",
                f"trainer.log_every_n_steps={max(1, args.steps // 5)}",
                f"data.batch_size={args.batch_size}",
                f"data.num_workers={args.workers}",
                "data.val_sequences=0",
                f"data.prepare_overrides=[{','.join(overrides)}]",
            ]
        )
        if args.device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        run(cfg, callbacks=[timer])
    except (Exception, SystemExit) as err:  # prepare_synthetic exits with a message; recorded for a GPU session
        record["error"] = f"{type(err).__name__}: {err}"
        record["traceback_tail"] = traceback.format_exc().splitlines()[-8:]
    steady = timer.times[args.warmup :]
    record.update(
        {
            "steps_timed": len(steady),
            "step_s_median": round(statistics.median(steady), 4) if steady else None,
            "step_s_mean": round(statistics.fmean(steady), 4) if steady else None,
            "first_step_s": round(timer.times[0], 3) if timer.times else None,
            "clips_per_s": round(args.batch_size / statistics.median(steady), 2) if steady else None,
            "clip_shape": timer.clip_shape,
            "loss_first": timer.losses[0] if timer.losses else None,
            "loss_last": timer.losses[-1] if timer.losses else None,
            "peak_gpu_mib": _peak_gpu_mib(args.device),
        }
    )
    out = args.out or f"train_step_{args.device}.json"
    path = write_result(record, out, device=args.device)
    print(f"bench/train_step.py: wrote {path}", file=sys.stderr)
    tmp.cleanup()
    if "error" in record:
        sys.exit(1)


if __name__ == "__main__":
    main()
