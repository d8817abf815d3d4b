"""Cost of a cached `prepare` against the first run, on the default synthetic dataset (2 x 48 frames, 320x256).

Runs `python -m pipeline prepare mix=synthetic` twice in fresh processes (what `make prepare-data` does) into a
temporary cache and prints one JSON line: both wall times and their ratio (the goal: a rerun with nothing changed
costs under 5% of the first run). Also written to bench/results/prepare_cache.json.
"""

from __future__ import annotations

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
    subprocess.run(cmd, cwd=REPO, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        raw, cache = Path(tmp) / "raw", Path(tmp) / "cache"
        # Render the raw clips first so the first run times the stages, not the generator.
        subprocess.run(
            [
                sys.executable,
                "-c",
                f"from pathlib import Path; from stages import GenerateConfig, "
                f"generate_synthetic; generate_synthetic(Path({str(raw)!r}), GenerateConfig())",
            ],
            cwd=REPO,
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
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
    write_result(result, "prepare_cache.json", compact=True)
    return result


if __name__ == "__main__":
    main()
