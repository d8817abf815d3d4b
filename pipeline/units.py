"""Running one unit: wipe its folder, call the stage's function, record its files (also inside worker processes)."""

from __future__ import annotations

import logging
import shutil
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.keys import canonical_json
from pipeline.manifest import UnitRecord, collect_unit_files
from pipeline.stage import RAW, StageSpec, UnitContext, UpstreamUnit, load_registry
from pipeline.store import FAILED_DIR, UNITS_DIR, write_json_atomic


@dataclass
class UnitTask:
    """Everything needed to run one unit; picklable, so it can go to a worker process."""

    spec: StageSpec | None
    """The stage; None when `spec_ref` names it (a spec may hold lambdas, which do not pickle)."""
    dataset: str
    """Dataset name."""
    unit: str
    """Unit id."""
    params: Any
    """Resolved Params."""
    runtime: Any
    """Resolved Runtime."""
    partial: Path
    """The stage's .partial folder."""
    source: Any
    """The raw Source when the stage reads "raw", else None."""
    upstream: dict[str, UpstreamUnit]
    """Upstream stage name -> its finished files for this unit."""
    spec_ref: tuple[str, str] | None = None
    """(registry module, stage name): how a worker process finds the spec by importing the registry."""

    def resolve_spec(self) -> StageSpec:
        """The spec, importing the registry module when it was sent by reference."""
        if self.spec is not None:
            return self.spec
        module, name = self.spec_ref
        stages = load_registry(module).STAGES
        if name not in stages:  # the registry changed on disk since the run started
            raise ValueError(f"registry {module!r} has no stage {name!r} (its stages: {sorted(stages)})")
        return stages[name]


@dataclass
class UnitResult:
    """How one unit went."""

    unit: str
    """Unit id."""
    record: UnitRecord | None
    """Its record on success."""
    error: str | None
    """One-line error on failure."""


def failed_path(partial: Path, unit: str) -> Path:
    """Where a unit's failure report goes."""
    return partial / FAILED_DIR / f"{unit}.json"


def record_path(partial: Path, unit: str) -> Path:
    """Where a unit's record goes."""
    return partial / UNITS_DIR / f"{unit}.json"


def write_failure(partial: Path, unit: str, error: str, tb: str) -> None:
    """Write `failed/<unit>.json` (error and traceback)."""
    write_json_atomic(failed_path(partial, unit), {"unit": unit, "error": error, "traceback": tb})


def execute_unit(task: UnitTask) -> UnitResult:
    """Run one unit into `<partial>/<unit>/` and write its record; a failure writes `failed/<unit>.json` instead.

    Never raises for an error of the unit itself, so one bad unit does not stop the others.
    """
    out_dir = task.partial / task.unit
    try:
        spec = task.resolve_spec()
        # Whatever an earlier, interrupted attempt left here is garbage: it has no record.
        if out_dir.exists():
            shutil.rmtree(out_dir)
        out_dir.mkdir(parents=True)
        inputs: dict[str, Any] = dict(task.upstream)
        if RAW in spec.inputs:
            inputs[RAW] = task.source.open(task.unit)
        ctx = UnitContext(
            dataset=task.dataset,
            unit=task.unit,
            params=task.params,
            runtime=task.runtime,
            out_dir=out_dir,
            inputs=inputs,
            log=logging.getLogger(f"pipeline.stage.{spec.name}"),
        )
        info = spec.run_unit(ctx)
        if info is None:
            info = {}
        if not isinstance(info, dict):
            raise TypeError(f"run_unit of stage {spec.name!r} must return a dict, got {type(info).__name__}")
        try:
            canonical_json(info)
        except (TypeError, ValueError) as e:
            raise ValueError(f"run_unit of stage {spec.name!r} returned info that is not plain JSON: {e}") from e
        record = UnitRecord(id=task.unit, files=collect_unit_files(out_dir), info=info)
        write_json_atomic(record_path(task.partial, task.unit), record.to_dict())
        failed = failed_path(task.partial, task.unit)
        if failed.exists():
            failed.unlink()
        return UnitResult(unit=task.unit, record=record, error=None)
    except Exception as e:  # noqa: BLE001 - the unit's error is reported, the other units go on
        error = f"{type(e).__name__}: {e}"
        write_failure(task.partial, task.unit, error, traceback.format_exc())
        return UnitResult(unit=task.unit, record=None, error=error)
