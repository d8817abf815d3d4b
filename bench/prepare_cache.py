"""Cost of a cached `prepare` against the first run, on the default synthetic dataset (2 x 48 frames, 320x256).

Runs `python -m pipeline prepare mix=synthetic` twice in fresh processes (what `make prepare-data` does) into a
temporary cache and prints one JSON line: both wall times and their ratio (the goal: a rerun with nothing changed
costs under 5% of the first run). Also written to bench/results/prepare_cache.json.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)

REPO = Path(__file__).resolve().parents[1]


def timed_prepare(raw: Path, cache: Path) -> float:
    cmd = [
        sys.executable,
        "-m",
        "pipeline",
        "prepare",
        "mix=synthetic",
        f"cache_root={cache}",
        f"datasets.synthetic.source.root={raw}",
    ]
    start = time.perf_counter()
    _run(cmd)
    return time.perf_counter() - start


def _run(cmd: list[str]) -> None:
    """Run `cmd` from the repository quietly; a failure raises with the end of its output (a bare exit status
    would say nothing of why a prepare failed)."""
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-20:])
        raise RuntimeError(f"{' '.join(cmd[:5])} ... exited with status {done.returncode}:\n{tail}")


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="prepare_cache.json", help="a name under bench/results/, or a path")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        raw, cache = Path(tmp) / "raw", Path(tmp) / "cache"
        # Render the raw clips first so the first run times the stages, not the generator.
        _run(
            [
                sys.executable,
                "-c",
                f"from pathlib import Path; from stages import GenerateConfig, "
                f"generate_synthetic; generate_synthetic(Path({str(raw)!r}), GenerateConfig())",
            ]
        )
        first = timed_prepare(raw, cache)
        second = timed_prepare(raw, cache)
    result = {
        "bench": "prepare_cache",
        "frames": 96,
        "first_run_s": round(first, 3),
        "cached_rerun_s": round(second, 3),
        "ratio": round(second / first, 4),
    }
    write_result(result, a.out, compact=True)
    return result


if __name__ == "__main__":
    main()
