"""Ctrl-C or SIGTERM (`stop.Terminated`, a KeyboardInterrupt) while units run in a pool stops them at once: the
queued units never start and the running ones' workers are ended, instead of the pool running everything first; and
the ended workers release what their units made (no resource tracker warning when the prepare exits)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pool_sleepy
import pytest

import pipeline.pool as pool
from pipeline.stop import Terminated

REPO = Path(__file__).resolve().parents[2]


def _assert_reaped(notes: Path) -> None:
    started = sorted(p.stem for p in notes.glob("*.pid"))
    # u0's worker may take u2 before the interrupt is handled (the executor hands workers max_workers + 1 items
    # ahead), but with both workers then busy for 60 s the last queued unit can never start
    assert "u0" in started and "u3" not in started
    for p in notes.glob("*.pid"):
        pid = int(p.read_text())
        with pytest.raises(ProcessLookupError):  # reaped: no worker goes on writing into the cache
            os.kill(pid, 0)


def test_an_interrupted_pool_stops_its_running_and_queued_units(tmp_path, monkeypatch):
    monkeypatch.setattr(pool, "_execute_announced", pool_sleepy.sleepy)
    t0 = time.monotonic()
    with pytest.raises(Terminated):
        pool.run_pooled(pool_sleepy.tasks(tmp_path), workers=2, bar=pool_sleepy.TermOnFirstUnit())
    assert time.monotonic() - t0 < 20  # not the 60 s units
    _assert_reaped(tmp_path)


def test_an_interrupted_pool_leaves_no_leaked_semaphore_warning(tmp_path):
    # The warning comes from the resource tracker as the main process exits, so only a process of its own shows it:
    # each unit's progress bar made a named semaphore in its worker, which SIGTERM's default action never unlinked.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(pool_sleepy.__file__).parent), str(REPO)])}
    t0 = time.monotonic()
    run = subprocess.run(
        [sys.executable, pool_sleepy.__file__, str(tmp_path)], env=env, capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 143, run.stderr
    assert time.monotonic() - t0 < 30  # not the 60 s units
    assert "leaked semaphore" not in run.stderr, run.stderr
    assert "resource_tracker" not in run.stderr, run.stderr
    _assert_reaped(tmp_path)
