"""A toy registry whose one stage, `crashy`, kills its own worker process (SIGKILL, as a segfault or the OOM killer
would) for chosen units; the raw data and source are engine_toy's."""

from __future__ import annotations

import os
import signal
import sys
from dataclasses import dataclass, field

from engine_toy import FolderSource, NoParams

from pipeline import StageSpec, UnitContext


@dataclass
class CrashRuntime:
    crash_units: list[str] = field(default_factory=list)
    """Units whose worker process is SIGKILLed."""
    main_pid: int = 0
    """The test's own process: never killed (a unit run there raises instead)."""
    exit_units: list[str] = field(default_factory=list)
    """Units that call sys.exit(3), as a library giving up might."""


def run_crashy(ctx: UnitContext) -> dict:
    if ctx.unit in ctx.runtime.exit_units:
        sys.exit(3)
    if ctx.unit in ctx.runtime.crash_units:
        if os.getpid() == ctx.runtime.main_pid:
            raise RuntimeError("crashy: would have killed the test process")
        os.kill(os.getpid(), signal.SIGKILL)
    (ctx.out_dir / "value.txt").write_text(str(sum(ctx.inputs["raw"])))
    return {"pid": os.getpid()}


STAGES = {
    "crashy": StageSpec(
        name="crashy", version=1, inputs=("raw",), Params=NoParams, Runtime=CrashRuntime, run_unit=run_crashy
    ),
}


def make_source(dataset: str, source_cfg: dict) -> FolderSource:
    return FolderSource(source_cfg["root"])
