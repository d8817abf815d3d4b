"""A stand-in for `pool._execute_announced` in spawn workers (importable by reference from tests/pipeline): notes
which unit started in which process, opens a progress bar as the stages' units do (by default tqdm makes a named
semaphore per process, registered with the resource tracker), sleeps the task's `seconds`, returns a plain result.

Run as a script (`python pool_sleepy.py NOTES`), it runs four such units in a pool of two workers, as
`test_pool_interrupt` does in-process, raises `stop.Terminated` at the first finished unit and exits 143, as the
CLI does: the resource tracker's warnings at that exit land on its stderr."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

from tqdm import tqdm

from pipeline.units import UnitResult


def sleepy(task) -> UnitResult:
    # whole or not at all: a worker the interrupt ends between opening and writing would leave an empty pid file
    note = Path(task.notes) / f"{task.unit}.pid"
    note.with_suffix(".tmp").write_text(str(os.getpid()))
    note.with_suffix(".tmp").replace(note)
    with open(os.devnull, "w") as sink, tqdm(total=1, file=sink) as bar:
        time.sleep(task.seconds)
        bar.update(1)
    return UnitResult(unit=task.unit, record=None, error="slept")


def tasks(notes: Path) -> list[SimpleNamespace]:
    """u0 returns at once; u1..u3 sleep 60 s (longer than any interrupted run may take)."""
    return [SimpleNamespace(unit=u, partial=notes, notes=str(notes), seconds=s)
            for u, s in [("u0", 0.0), ("u1", 60.0), ("u2", 60.0), ("u3", 60.0)]]  # fmt: skip


class TermOnFirstUnit:
    """A progress counter that raises `stop.Terminated` at the first finished unit, as the SIGTERM handler raises it
    in the main thread."""

    def update(self, n: int = 1) -> None:
        from pipeline.stop import Terminated

        raise Terminated()


def _interrupted_run(notes: Path) -> int:
    import pipeline.pool as pool
    from pipeline.stop import Terminated

    pool._execute_announced = sleepy  # by reference: the spawn workers import this module
    try:
        pool.run_pooled(tasks(notes), workers=2, bar=TermOnFirstUnit())
    except Terminated:
        return 143
    return 0


if __name__ == "__main__":
    sys.exit(_interrupted_run(Path(sys.argv[1])))
