"""A worker process that dies (SIGKILL) under --workers N fails only the unit it was running."""

from __future__ import annotations

import json
import os

import engine_toy
import pytest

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


class _Counter:
    def __init__(self):
        self.n = 0

    def update(self, n: int = 1) -> None:
        self.n += n


def _scripted_rounds(monkeypatch, script):
    """Replace pool k by `script[k]` = (units the broken pool left unfinished, units a worker had taken); pools past
    the script finish every unit."""
    from types import SimpleNamespace

    import pipeline.pool as pool

    pools = []

    def fake_round(tasks, workers, bar):
        pools.append((len(tasks), workers))
        left, taken = script[len(pools) - 1] if len(pools) <= len(script) else (set(), set())
        done = [SimpleNamespace(unit=t.unit, record={}, error=None) for t in tasks if t.unit not in left]
        for _ in done:
            bar.update(1)
        unfinished = [t for t in tasks if t.unit in left]
        return pool._PoolRound(results=done, unfinished=unfinished, started=dict.fromkeys(taken, 1), exit_codes={})

    monkeypatch.setattr(pool, "_pool_round", fake_round)
    return pool, pools


def test_a_unit_alone_in_its_pool_that_kills_it_fails_at_once_and_is_counted(monkeypatch, tmp_path):
    from types import SimpleNamespace

    pool, pools = _scripted_rounds(monkeypatch, [({"u0"}, {"u0"})])
    bar = _Counter()
    res = pool.run_pooled([SimpleNamespace(unit="u0", partial=tmp_path / "none")], workers=4, bar=bar)
    assert pools == [(1, 1)]  # run once: in a pool of one worker the unit it took is the culprit
    assert [r.unit for r in res] == ["u0"] and "worker process died" in res[0].error and bar.n == 1


def test_a_worker_dying_idle_costs_a_new_parallel_pool_not_the_parallelism(monkeypatch, tmp_path):
    from types import SimpleNamespace

    tasks = [SimpleNamespace(unit=f"u{i}", partial=tmp_path / "none") for i in range(10)]
    pool, pools = _scripted_rounds(monkeypatch, [({t.unit for t in tasks}, set())])  # broken, no unit running
    bar = _Counter()
    res = pool.run_pooled(tasks, workers=4, bar=bar)
    assert pools == [(10, 4), (10, 4)] and sorted(r.unit for r in res) == sorted(t.unit for t in tasks)
    assert all(r.error is None for r in res) and bar.n == 10


def test_a_unit_calling_sys_exit_fails_alone_in_the_main_process_and_in_workers(tmp_path):
    for workers in (1, 2):
        cfg = _cfg(tmp_path / str(workers), "stages.crashy.runtime.exit_units=[u2]")
        o = prepare(cfg, RunOptions(workers=workers)).get("alpha", "crashy")
        assert o.state == FAILED and list(o.failed) == ["u2"] and o.done == 3, workers
        assert o.failed["u2"] == "SystemExit: 3"


def test_prepare_flags_are_not_abbreviated(capsys):
    # the resume line rewrites --only / --from by their full names: an abbreviation would slip past it
    from pipeline.cli import main

    with pytest.raises(SystemExit):
        main(["prepare", "--onl", "double"])
    assert "unrecognized arguments: --onl" in capsys.readouterr().err
