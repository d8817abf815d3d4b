"""Engine overhead: a fully cached rerun over 1,000 units, and fingerprinting a raw folder of 10,000 files.

Prints one JSON line and writes it to bench/results/engine.json. Targets: cached rerun < 1 s, fingerprint < 1 s.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)

from pipeline import Registry, RunOptions, StageSpec, UnitContext, compose, prepare  # noqa: E402
from pipeline.keys import fingerprint_source, scan_files  # noqa: E402

N_UNITS = 1000
N_FILES = 10_000


class FlatSource:
    """Units are sub-folders of root."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def units(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir() if p.is_dir())

    def files(self, unit: str) -> list[Path]:
        return scan_files(self.root / unit)

    def open(self, unit: str) -> Path:
        return self.root / unit


@dataclass
class EchoParams:
    suffix: str = "!"
    """Appended to the copied text."""


def run_echo(ctx: UnitContext) -> dict:
    text = (ctx.inputs["raw"] / "x.txt").read_text() + ctx.params.suffix
    (ctx.out_dir / "y.txt").write_text(text)
    return {"chars": len(text)}


REGISTRY = Registry(
    STAGES={"echo": StageSpec(name="echo", version=1, inputs=("raw",), Params=EchoParams, run_unit=run_echo)},
    make_source=lambda name, cfg: FlatSource(cfg["root"]),
    name="bench.engine",
)


def _write_tree(root: Path, n_units: int, files_per_unit: int) -> None:
    for u in range(n_units):
        d = root / f"u{u:05d}"
        d.mkdir(parents=True)
        for f in range(files_per_unit):
            (d / ("x.txt" if f == 0 else f"f{f}.txt")).write_text(str(u))


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="engine.json", help="a name under bench/results/, or a path")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        raw = tmp / "raw"
        _write_tree(raw, N_UNITS, 1)
        cfg_dir = tmp / "configs"
        (cfg_dir / "mixes").mkdir(parents=True)
        (cfg_dir / "datasets").mkdir()
        (cfg_dir / "prepare.yaml").write_text(f"cache_root: {tmp / 'cache'}\nmix: bench\nprogress: false\n")
        (cfg_dir / "mixes" / "bench.yaml").write_text("datasets: [{name: flat}]\n")
        (cfg_dir / "datasets" / "flat.yaml").write_text(f"name: flat\nsource: {{root: {raw}}}\nstages: [echo]\n")

        t0 = time.perf_counter()
        cfg = compose(cfg_dir, [], registry=REGISTRY)
        first = prepare(cfg, RunOptions())
        first_s = time.perf_counter() - t0
        assert first.ok and first.outcomes[0].state == "done", first.outcomes

        os.sync()
        t0 = time.perf_counter()
        cfg = compose(cfg_dir, [], registry=REGISTRY)
        t1 = time.perf_counter()
        again = prepare(cfg, RunOptions())
        t2 = time.perf_counter()
        assert again.outcomes[0].state == "cached", again.outcomes

        big = tmp / "raw10k"
        _write_tree(big, N_FILES // 100, 100)
        src = FlatSource(big)
        # Flush the 10^4 files just written: the timing is of fingerprinting existing raw data, not of writeback.
        os.sync()
        t3 = time.perf_counter()
        fp = fingerprint_source(src, src.units())
        fp_s = time.perf_counter() - t3
        t4 = time.perf_counter()
        assert fingerprint_source(src, src.units()) == fp
        fp_warm_s = time.perf_counter() - t4
        assert len(fp) == 64 and sum(len(src.files(u)) for u in src.units()) == N_FILES

    result = {
        "bench": "engine",
        "units": N_UNITS,
        "first_run_s": round(first_s, 3),
        "cached_rerun_s": round(t2 - t0, 3),
        "cached_rerun_compose_s": round(t1 - t0, 3),
        "cached_rerun_prepare_s": round(t2 - t1, 3),
        "fingerprint_files": N_FILES,
        "fingerprint_s": round(fp_s, 3),
        "fingerprint_warm_s": round(fp_warm_s, 3),
        "targets_met": (t2 - t0) < 1.0 and fp_s < 1.0,
    }
    write_result(result, a.out, compact=True)
    return result


if __name__ == "__main__":
    main()
