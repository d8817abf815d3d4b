"""A worker process that dies (SIGKILL) under --workers N fails only the unit it was running."""

from __future__ import annotations

import json
import os

import engine_toy

from pipeline.config import compose
from pipeline.runner import FAILED, RunOptions, prepare, summary


def _cfg(tmp_path, *overrides):
    raw = tmp_path / "raw"
    if not raw.is_dir():  # written once: rewriting it would give new mtimes, hence new keys
        engine_toy.write_raw(raw, n_units=4)
    cfg_dir = engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache", ("crashy",), "crash_toy")
    return compose(cfg_dir, [f"stages.crashy.runtime.main_pid={os.getpid()}", *overrides])


def test_only_the_crashing_unit_fails_and_the_others_finish(tmp_path):
    cfg = _cfg(tmp_path, "stages.crashy.runtime.crash_units=[u1]")
    res = prepare(cfg, RunOptions(workers=2))
    o = res.get("alpha", "crashy")
    assert o.state == FAILED and list(o.failed) == ["u1"]
    assert "worker process died (killed by signal SIGKILL" in o.failed["u1"]
    assert o.done == 3 and sorted(p.stem for p in (o.path / "units").glob("*.json")) == ["u0", "u2", "u3"]
    for u in ("u0", "u2", "u3"):  # each ran in a worker, and exactly once (its record is the one of that run)
        rec = json.loads((o.path / "units" / f"{u}.json").read_text())
        assert rec["info"]["pid"] != os.getpid()
        assert (o.path / u / "value.txt").read_text() == str(sum(int(u[1:]) * 10 + j for j in range(2)))
    assert json.loads((o.path / "failed" / "u1.json").read_text())["error"] == o.failed["u1"]
    lines = summary(res, "RESUME")
    (hint,) = [line for line in lines if "to leave them out" in line]
    assert "exclude: [u1] " in hint and "u0" not in hint and "u2" not in hint
    # the crash gone, the resume runs only u1 (alone, in a worker: it no longer takes the main process down)
    cfg = _cfg(tmp_path)
    res = prepare(cfg, RunOptions(workers=2))
    o = res.get("alpha", "crashy")
    assert res.ok and o.ran == ["u1"] and o.reused == []


def test_a_unit_that_always_crashes_ends_and_the_rest_still_runs(tmp_path):
    # every unit but u3 kills its worker: bounded retries, each crasher fails once, u3 finishes
    cfg = _cfg(tmp_path, "stages.crashy.runtime.crash_units=[u0,u1,u2]")
    res = prepare(cfg, RunOptions(workers=2))
    o = res.get("alpha", "crashy")
    assert o.state == FAILED and sorted(o.failed) == ["u0", "u1", "u2"] and o.done == 1
    assert all("SIGKILL" in e for e in o.failed.values())
