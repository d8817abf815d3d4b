"""A toy registry whose one stage, `crashy`, kills its own process for chosen units (SIGKILL, as the OOM killer
would, or a real segfault), raises, or is interrupted; the raw data and source are engine_toy's.

Every unit notes in its info the pid its started marker named while it ran (`marker_pid`, None without one), so
tests see the marker the engine left for it."""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path

from engine_toy import FolderSource, NoParams

from pipeline import StageSpec, UnitContext
from pipeline.store import PARTIAL_SUFFIX, lock_path
from pipeline.units import UnitLocks, read_started


@dataclass
class CrashRuntime:
    crash_units: list[str] = field(default_factory=list)
    """Units whose worker process is SIGKILLed."""
    main_pid: int = 0
    """The test's own process: never killed (a unit run there raises instead)."""
    exit_units: list[str] = field(default_factory=list)
    """Units that call sys.exit(3), as a library giving up might."""
    segv_units: list[str] = field(default_factory=list)
    """Units that really segfault (a NULL read through ctypes), as a native library on a corrupt file might."""
    fail_units: list[str] = field(default_factory=list)
    """Units that raise RuntimeError (naming the pid of their started marker)."""
    interrupt_units: list[str] = field(default_factory=list)
    """Units that raise KeyboardInterrupt, as Ctrl-C in the middle of a unit does."""


def marker_pid(ctx: UnitContext) -> int | None:
    """The pid the unit's started marker names now (the unit folder is `<stage>/<key16>.partial/<unit>`)."""
    stage_root = ctx.out_dir.parent.parent
    key16 = ctx.out_dir.parent.name.removesuffix(PARTIAL_SUFFIX)
    marker = read_started(UnitLocks(lock_path(Path(stage_root), key16)), ctx.unit)
    return None if marker is None else marker.pid


def _kill_self(ctx: UnitContext, how) -> None:
    if os.getpid() == ctx.runtime.main_pid:
        raise RuntimeError("crashy: would have killed the test process")
    how()


def _segfault() -> None:
    ctypes.string_at(0)  # strlen(NULL): SIGSEGV


def run_crashy(ctx: UnitContext) -> dict:
    rt = ctx.runtime
    seen = marker_pid(ctx)
    if ctx.unit in rt.exit_units:
        sys.exit(3)
    if ctx.unit in rt.crash_units:
        _kill_self(ctx, lambda: os.kill(os.getpid(), signal.SIGKILL))
    if ctx.unit in rt.segv_units:
        _kill_self(ctx, _segfault)
    if ctx.unit in rt.fail_units:
        raise RuntimeError(f"crashy: failing on purpose (started marker pid {seen})")
    if ctx.unit in rt.interrupt_units:
        raise KeyboardInterrupt
    (ctx.out_dir / "value.txt").write_text(str(sum(ctx.inputs["raw"])))
    return {"pid": os.getpid(), "marker_pid": seen}


STAGES = {
    "crashy": StageSpec(
        name="crashy", version=1, inputs=("raw",), Params=NoParams, Runtime=CrashRuntime, run_unit=run_crashy
    ),
}


def make_source(dataset: str, source_cfg: dict) -> FolderSource:
    return FolderSource(source_cfg["root"])
