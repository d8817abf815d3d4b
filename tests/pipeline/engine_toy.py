"""A toy registry for the engine tests: raw units are folders of text files holding integers.

Stages: `count` (raw -> sum of the integers times `scale`), `double` (count -> twice that), `weighted`
(raw, with a keyed weights file). Runtime knobs (never keyed) let tests slow units down, make chosen units fail
and count run_unit calls (one file per call in `calls_dir`).
"""

from __future__ import annotations

import errno
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from pipeline import StageSpec, UnitContext, atomic_write
from pipeline.keys import scan_files


class FolderSource:
    """Units are the sub-folders of `root`."""

    def __init__(self, root: str):
        self.root = Path(root)

    def units(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir() if p.is_dir())

    def files(self, unit: str) -> list[Path]:
        return scan_files(self.root / unit)

    def open(self, unit: str) -> list[int]:
        return [int(p.read_text()) for p in self.files(unit)]


@dataclass
class CountParams:
    scale: int = 1
    """Multiplier of the sum."""
    tag: str = "a"
    """Written beside the value."""


@dataclass
class ToyRuntime:
    sleep: float = 0.0
    """Seconds each unit sleeps (to interrupt a run in the middle)."""
    fail_units: list[str] = field(default_factory=list)
    """Units that raise."""
    disk_full_units: list[str] = field(default_factory=list)
    """Units that raise OSError ENOSPC, as a write on a full disk does."""
    calls_dir: str = ""
    """If set, every run_unit call writes a file <stage>-<unit>-<n> here."""
    batch_size: int = 1
    """A knob that must never change the key."""


def _note_call(ctx: UnitContext, stage: str) -> None:
    if ctx.runtime.calls_dir:
        d = Path(ctx.runtime.calls_dir)
        d.mkdir(parents=True, exist_ok=True)
        n = len(list(d.glob(f"{stage}-{ctx.unit}-*")))
        (d / f"{stage}-{ctx.unit}-{n}").write_text(str(os.getpid()))
    if ctx.runtime.sleep:
        time.sleep(ctx.runtime.sleep)
    if ctx.unit in ctx.runtime.fail_units:
        raise RuntimeError(f"injected failure in unit {ctx.unit}")
    if ctx.unit in ctx.runtime.disk_full_units:
        raise OSError(errno.ENOSPC, f"No space left on device (injected in unit {ctx.unit})")


def run_count(ctx: UnitContext) -> dict:
    _note_call(ctx, "count")
    value = sum(ctx.inputs["raw"]) * ctx.params.scale
    with atomic_write(ctx.out_dir / "value.txt") as tmp:
        tmp.write_text(f"{ctx.params.tag} {value}\n")
    (ctx.out_dir / "sub").mkdir()
    (ctx.out_dir / "sub" / "unit.txt").write_text(ctx.unit)
    return {"value": value}


@dataclass
class DoubleParams:
    factor: int = 2
    """Multiplier of the upstream value."""


def run_double(ctx: UnitContext) -> dict:
    _note_call(ctx, "double")
    up = ctx.inputs["count"]
    value = up.info["value"] * ctx.params.factor
    assert up.files["value.txt"].read_text().split()[1] == str(up.info["value"])
    (ctx.out_dir / "value.txt").write_text(f"{value}\n")
    return {"value": value}


@dataclass
class WeightedParams:
    weights: str = ""
    """Path of a weights file; its sha256 enters the key."""


def run_weighted(ctx: UnitContext) -> dict:
    _note_call(ctx, "weighted")
    w = int(Path(ctx.params.weights).read_text()) if ctx.params.weights else 1
    (ctx.out_dir / "value.txt").write_text(str(w * sum(ctx.inputs["raw"])))
    return {}


STAGES = {
    "count": StageSpec(
        name="count", version=1, inputs=("raw",), Params=CountParams, Runtime=ToyRuntime, run_unit=run_count
    ),
    "double": StageSpec(
        name="double", version=1, inputs=("count",), Params=DoubleParams, Runtime=ToyRuntime, run_unit=run_double
    ),
    "weighted": StageSpec(
        name="weighted",
        version=1,
        inputs=("raw",),
        Params=WeightedParams,
        Runtime=ToyRuntime,
        run_unit=run_weighted,
        hashed_files=lambda p: [Path(p.weights)] if p.weights else [],
    ),
}


def make_source(dataset: str, source_cfg: dict) -> FolderSource:
    return FolderSource(source_cfg["root"])


def write_raw(root: Path, n_units: int = 4, files_per_unit: int = 2) -> Path:
    """Raw folder: unit u<i>/f<j>.txt holds i*10 + j."""
    for i in range(n_units):
        for j in range(files_per_unit):
            p = root / f"u{i}" / f"f{j}.txt"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(str(i * 10 + j))
    return root


@dataclass
class NoParams:
    n: int = 1
    """Unused."""


def one_unit_task(tmp_path: Path, run, **task_kw):
    """(unit task, its stage's partial folder) of a one-stage toy: unit u0 of a one-unit raw folder under
    `tmp_path`, run by `run(ctx)`; `task_kw` go to UnitTask (locks=, progress=, ...)."""
    from pipeline.store import PARTIAL_SUFFIX
    from pipeline.units import UnitTask

    spec = StageSpec(name="s", version=1, inputs=("raw",), Params=NoParams, run_unit=run)
    raw = tmp_path / "raw"
    src = FolderSource(str(raw if (raw / "u0").is_dir() else write_raw(raw, n_units=1)))
    partial = tmp_path / "s" / f"k{PARTIAL_SUFFIX}"
    return UnitTask(spec, "d", "u0", NoParams(), None, partial, src, {}, **task_kw), partial


def write_configs(
    cfg_dir: Path, raw: Path, cache: Path, stages=("count", "double"), registry: str = "engine_toy"
) -> Path:
    """A configs folder with one dataset `alpha` in mix `toy`."""
    (cfg_dir / "mixes").mkdir(parents=True, exist_ok=True)
    (cfg_dir / "datasets").mkdir(exist_ok=True)
    (cfg_dir / "stages").mkdir(exist_ok=True)
    (cfg_dir / "prepare.yaml").write_text(
        f"registry: {registry}\ncache_root: {cache}\nmix: toy\nworkers: 1\nprogress: false\n"
    )
    (cfg_dir / "mixes" / "toy.yaml").write_text("datasets:\n  - {name: alpha, weight: 1.0}\n")
    (cfg_dir / "datasets" / "alpha.yaml").write_text(
        f"name: alpha\nsource: {{root: {raw}}}\nstages: [{', '.join(stages)}]\n"
    )
    (cfg_dir / "stages" / "count.yaml").write_text("params:\n  scale: 1\nruntime:\n  batch_size: 1\n")
    return cfg_dir
