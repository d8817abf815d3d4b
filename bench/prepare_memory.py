"""Data-preparation memory benchmark: does each stage's peak RSS stay flat as the video gets longer? (one JSON line)

Usage: .venv/bin/python bench/prepare_memory.py [--lengths 40,320] [--cache DIR] [--slack-mib 16] [--out NAME]
Writes bench/results/prepare_memory.json.

README claims every stage reads and writes frame by frame (or in `runtime.batch_size` chunks), so its memory does
not grow with the video. This checks it on the real `synthetic` mix at its default settings (320x256; rectify,
stereo_depth with SGBM, optical_flow with DIS, video_depth with the `stereo` backend, pack) for one rendered
sequence at each length: every stage runs in a fresh process as `python -m pipeline prepare ... --only STAGE` does
(`pipeline.cli.main`), and its `peak_rss_mib` is that process's VmHWM when the engine returns. `process_peak_mib`,
its `ru_maxrss` from `os.wait4` on that one child, also counts the interpreter's shutdown (~125 MiB more once torch
is imported). Each length gets its own cache, so nothing is cached between them.

The check, per stage: peak(long) <= ratio * peak(short) + slack. The ratio (1.1) absorbs allocator and h5py
cache jitter that scales with the process; the slack (16 MiB by default) is what may legitimately grow with T:
per-frame bookkeeping (poses, timestamps, HDF5 chunk indices, tqdm, unit records: a few KB per frame) and
run-to-run noise (pack's peak moved by up to 4 MiB between runs of the same length; its process peak, shutdown
included, by up to 25 MiB, which is why the check reads the former). It is kept below the smallest whole-video
buffer a stage could hold by mistake, so such a buffer fails the check: (long - short) frames of one bool mask at
320x256 are 280 x 80 KiB = 22 MiB for the default 40 / 320 frames. The ratio is loose for pack, whose process
imports torch (through webdataset, ~430 MiB resident): 10 % of its ~585 MiB is ~58 MiB, so read pack's
`growth_kib_per_frame` too; tests/stages/test_stages_memory.py checks every stage exactly by counting the frames
it holds.

A process's baseline (interpreter, numpy, OpenCV, h5py, the engine) is recorded too: `baseline_mib` is the peak of
the same command rerun when everything is cached (it plans, checks the records and exits), so `peak - baseline` is
roughly what the stage's work held; pack imports webdataset (and so torch) only when it packs, so its baseline
leaves torch out. rectify's process also holds what its raw adapter holds while it iterates a sequence (see the
adapter's docstring: `endo3r.data.synthetic_npz` for this mix), so its growth may be the adapter's, not the stage's.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)
from _synthetic_mix import REPO

STAGES = ("rectify", "stereo_depth", "optical_flow", "video_depth", "pack")
"""The synthetic mix's stages, in dependency order (configs/datasets/synthetic.yaml)."""

RATIO = 1.1
"""Allowed relative growth of a stage's peak RSS from the short to the long video."""

_RENDER = (
    "import sys; from pathlib import Path; from stages import GenerateConfig, generate_synthetic; "
    "generate_synthetic(Path(sys.argv[1]), GenerateConfig(sequences=1, frames=int(sys.argv[2])))"
)
# `python -m pipeline` plus the high-water mark when the engine returns, written to argv[1]: the interpreter's own
# shutdown afterwards adds ~125 MiB once torch is imported (pack's webdataset; `python -c "import webdataset"` peaks
# at 633 MiB, 508 MiB with os._exit), which is no memory of the stage's work.
_STAGE = (
    "import sys; from pathlib import Path; from pipeline.cli import main; rc = main(sys.argv[2:]); "
    "Path(sys.argv[1]).write_text(next(l for l in open('/proc/self/status') if l.startswith('VmHWM:')).split()[1]); "
    "sys.exit(rc)"
)


def run_measured(cmd: list[str], log_path: Path, hwm_path: Path | None = None) -> dict:
    """Run `cmd` in the repository root and return its wall time and peak RSS.

    Args:
        cmd: the command line.
        log_path: file that receives the command's stdout and stderr (read when it fails).
        hwm_path: where the command writes its own VmHWM (KiB) when its work is done (`_STAGE`), or None.

    Returns:
        {"process_peak_mib": the whole process's ru_maxrss, "wall_s": float} and, with `hwm_path`,
        "peak_rss_mib": the high-water mark when the work was done.

    Raises:
        SystemExit: the command failed (its log's tail is printed).
    """
    env = dict(os.environ, PYTHONPATH=str(REPO), TQDM_DISABLE="1")
    t0 = time.perf_counter()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
        # wait4 on this one child: RUSAGE_CHILDREN would be the maximum over every child so far.
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = log_path.read_text()[-3000:]
        raise SystemExit(f"{' '.join(cmd)} failed with exit status {proc.returncode}:\n{tail}")
    out = {"process_peak_mib": round(usage.ru_maxrss / 1024, 1), "wall_s": round(wall, 2)}  # KiB on Linux
    if hwm_path is not None:
        out["peak_rss_mib"] = round(int(hwm_path.read_text()) / 1024, 1)
    return out


def stage_output(cache: Path, stage: str) -> dict:
    """Size of a finished stage's folder `cache/synthetic/<stage>/<key16>/` (the only key in a fresh cache)."""
    folders = [p for p in (cache / "synthetic" / stage).iterdir() if p.is_dir() and not p.name.startswith(".")]
    if len(folders) != 1:
        raise SystemExit(f"{cache / 'synthetic' / stage}: expected one finished key folder, found {folders}")
    files = [p for p in folders[0].rglob("*") if p.is_file()]
    return {"output_bytes": sum(p.stat().st_size for p in files), "output_files": len(files)}


def measure_length(base: Path, frames: int) -> dict:
    """Render one synthetic sequence of `frames` frames and prepare it stage by stage, one fresh process each.

    Returns:
        {"render": {...}, "stages": {stage: {peak_rss_mib, process_peak_mib, wall_s, baseline_mib, output_bytes,
        ...}}}.
    """
    cache, raw = base / f"cache_{frames}", base / f"raw_{frames}" / "synthetic"
    logs = base / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    reused = (raw / "sequence_0000.npz").is_file()  # a rerun over the same --cache keeps the (slow) rendering
    render = run_measured([py, "-c", _RENDER, str(raw), str(frames)], logs / f"render_{frames}.log")
    render["reused"] = reused
    if cache.exists():  # every stage must really run: a cached unit would measure only the engine's check
        shutil.rmtree(cache)
    overrides = [
        "mix=synthetic",
        f"cache_root={cache}",
        f"datasets.synthetic.source.root={raw}",
        f"datasets.synthetic.source.generate.frames={frames}",
        "datasets.synthetic.source.generate.sequences=1",
    ]
    stages = {}
    for stage in STAGES:
        hwm = logs / f"{stage}_{frames}.hwm"
        cmd = [py, "-c", _STAGE, str(hwm), "prepare", *overrides, "--only", stage]
        rec = run_measured(cmd, logs / f"{stage}_{frames}.log", hwm)
        rec["baseline_mib"] = run_measured(cmd, logs / f"{stage}_{frames}_cached.log", hwm)["peak_rss_mib"]
        rec.update(stage_output(cache, stage))
        rec["output_bytes_per_frame"] = round(rec["output_bytes"] / frames)
        stages[stage] = rec
        print(f"{frames} frames {stage}: {json.dumps(rec)}", file=sys.stderr, flush=True)
    return {"render": render, "stages": stages}


def check(short: dict, long: dict, extra_frames: int, slack_mib: float) -> dict:
    """Per stage: the allowed long-video peak, the growth (also per extra frame), and whether it passes."""
    out = {}
    for stage in STAGES:
        a, b = short[stage]["peak_rss_mib"], long[stage]["peak_rss_mib"]
        limit = RATIO * a + slack_mib
        out[stage] = {
            "growth_mib": round(b - a, 1),
            # What one more frame costs: compare with a frame's arrays (RGB 240 KiB, bool mask 80 KiB at 320x256).
            "growth_kib_per_frame": round((b - a) * 1024 / extra_frames, 1),
            "limit_mib": round(limit, 1),
            "ok": b <= limit,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lengths", default="40,320", help="short,long frames of the rendered sequence")
    ap.add_argument(
        "--cache", type=Path, help="work folder (default: a temporary one); its renders are reused, its caches redone"
    )
    ap.add_argument("--slack-mib", type=float, default=16.0, help="constant allowance of the check, MiB")
    ap.add_argument("--out", default="prepare_memory.json", help="result file name under bench/results/")
    args = ap.parse_args(argv)
    try:
        short_n, long_n = (int(x) for x in args.lengths.split(","))
    except ValueError:
        raise SystemExit(f"--lengths {args.lengths!r}: expected two integers SHORT,LONG, e.g. 40,320") from None
    if not 2 <= short_n < long_n:
        raise SystemExit(f"--lengths {args.lengths!r}: expected 2 <= SHORT < LONG")
    with tempfile.TemporaryDirectory(prefix="prepare_memory_") as tmp:
        base = args.cache or Path(tmp)
        runs = {n: measure_length(base, n) for n in (short_n, long_n)}
    verdict = check(runs[short_n]["stages"], runs[long_n]["stages"], long_n - short_n, args.slack_mib)
    record = {
        "bench": "prepare_memory",
        "lengths": [short_n, long_n],
        "resolution": [320, 256],
        "check": f"peak_rss(long) <= {RATIO} * peak_rss(short) + {args.slack_mib} MiB per stage",
        "ok": all(v["ok"] for v in verdict.values()),
        "verdict": verdict,
        "runs": {str(n): runs[n] for n in (short_n, long_n)},
    }
    write_result(record, args.out)
    return 0 if record["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
