"""`status` names a unit a `--workers 1` prepare started and never finished (its started marker is left, the
partial folder has no record of it), reading files only."""

from __future__ import annotations

import os

import engine_toy

from pipeline.cli import main
from pipeline.config import compose
from pipeline.runner import RunOptions, prepare
from pipeline.units import UnitLocks, mark_started


def test_status_notes_a_started_unit_without_a_record(tmp_path, capsys):
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=3)
    cfg_dir = engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache", ("crashy",), "crash_toy")
    overrides = [f"stages.crashy.runtime.main_pid={os.getpid()}", "stages.crashy.runtime.fail_units=[u1]"]
    res = prepare(compose(cfg_dir, overrides), RunOptions(workers=1))  # u1 fails: the folder stays partial
    o = res.get("alpha", "crashy")
    assert o.done == 2 and list(o.failed) == ["u1"]
    lock = next((tmp_path / "cache" / ".locks" / "alpha" / "crashy").glob("*.lock"))
    mark_started(UnitLocks(lock), "u1")  # what a process that died in u1 leaves
    mark_started(UnitLocks(lock), "u0")  # finished (it has a record): never noted
    argv = ["status", "--configs-dir", str(cfg_dir), *overrides]
    before = sorted(p for p in (tmp_path / "cache").rglob("*"))
    capsys.readouterr()
    assert main(argv) == 0
    out = capsys.readouterr().out
    (line,) = [ln for ln in out.splitlines() if "was started by" in ln]
    assert line.startswith(f"note: crashy[alpha]: unit u1 was started by pid {os.getpid()} on ")
    assert "alone in a worker process" in line
    assert sorted(p for p in (tmp_path / "cache").rglob("*")) == before  # status wrote nothing
