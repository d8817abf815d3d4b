"""prepare / status on the toy registry: caching, failures and resume, damage detection, shards, dry runs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import engine_toy
import pytest

from pipeline.config import compose
from pipeline.runner import RunOptions, prepare, shard_units, summary
from pipeline.status import collect_status, format_table


class Toy:
    """A raw folder of 4 units, configs and a cache root under tmp_path; counts run_unit calls."""

    def __init__(self, tmp_path: Path, n_units: int = 4, stages=("count", "double")):
        self.raw = engine_toy.write_raw(tmp_path / "raw", n_units=n_units)
        self.cache = tmp_path / "cache"
        self.calls = tmp_path / "calls"
        self.cfg_dir = engine_toy.write_configs(tmp_path / "configs", self.raw, self.cache, stages=stages)

    def cfg(self, *overrides: str):
        return compose(
            self.cfg_dir,
            [
                f"stages.count.runtime.calls_dir={self.calls}",
                f"stages.double.runtime.calls_dir={self.calls}",
                *overrides,
            ],
        )

    def run(self, *overrides: str, **opts):
        return prepare(self.cfg(*overrides), RunOptions(**opts))

    def called(self, stage: str) -> list[str]:
        """Units run_unit was called for (one entry per call), sorted."""
        if not self.calls.is_dir():
            return []
        return sorted(p.name.split("-")[1] for p in self.calls.glob(f"{stage}-*"))

    def reset_calls(self):
        for p in self.calls.glob("*"):
            p.unlink()

    def stage_root(self, stage: str) -> Path:
        return self.cache / "alpha" / stage

    def final(self, stage: str) -> Path:
        (d,) = [p for p in self.stage_root(stage).iterdir() if not p.name.startswith(".") and "." not in p.name]
        return d

    def states(self, *overrides: str) -> dict[str, str]:
        return {r.stage: r.cell for r in collect_status(self.cfg(*overrides))}


def test_full_run_then_cached_rerun(tmp_path, caplog):
    toy = Toy(tmp_path)
    res = toy.run()
    assert res.ok and [o.state for o in res.outcomes] == ["done", "done"]
    assert toy.called("count") == ["u0", "u1", "u2", "u3"] and toy.called("double") == ["u0", "u1", "u2", "u3"]
    final = toy.final("double")
    manifest = json.loads((final / "manifest.json").read_text())
    # u2 holds 20 and 21: count = 41, double = 82; the manifest lists units sorted with their info.
    assert [u["id"] for u in manifest["units"]] == ["u0", "u1", "u2", "u3"]
    assert manifest["units"][2]["info"] == {"value": 82} and (final / "u2" / "value.txt").read_text() == "82\n"
    assert manifest["key"][:16] == final.name and manifest["totals"]["units"] == 4
    assert sorted(p.name for p in final.iterdir()) == [
        "key.json",
        "manifest.json",
        "run_info.json",
        "u0",
        "u1",
        "u2",
        "u3",
        "units",
    ]
    toy.reset_calls()
    caplog.set_level("INFO")
    res = toy.run()
    assert [o.state for o in res.outcomes] == ["cached", "cached"] and toy.called("count") == []
    assert f"count[alpha] up to date (key {toy.final('count').name}), skipping" in caplog.text


def test_crash_at_unit_k_leaves_no_final_and_rerun_does_only_the_rest(tmp_path):
    toy = Toy(tmp_path)
    res = toy.run("stages.count.runtime.fail_units=[u2]")
    count = res.get("alpha", "count")
    assert count.state == "failed" and count.done == 3 and set(count.failed) == {"u2"}
    assert "injected failure in unit u2" in count.failed["u2"]
    # the other units still ran; nothing appears under the final name; downstream is skipped
    assert toy.called("count") == ["u0", "u1", "u2", "u3"]
    assert [p.name for p in toy.stage_root("count").iterdir()] == [count.path.name]
    assert count.path.name.endswith(".partial")
    failure = json.loads((count.path / "failed" / "u2.json").read_text())
    assert "RuntimeError" in failure["error"] and "Traceback" in failure["traceback"]
    assert res.get("alpha", "double").state == "skipped" and not toy.stage_root("double").exists()
    assert not res.ok
    assert toy.states() == {"count": "partial 3/4 (failed: u2)", "double": "missing"}
    lines = summary(res, "python -m pipeline prepare mix=toy")
    assert "FAILED count[alpha]: 3/4 units done" in lines and any("unit u2: RuntimeError" in ln for ln in lines)
    assert lines[-1] == "to resume (finished units are kept): python -m pipeline prepare mix=toy"

    toy.reset_calls()
    res = toy.run()
    assert res.ok and toy.called("count") == ["u2"] and toy.called("double") == ["u0", "u1", "u2", "u3"]
    assert not (toy.final("count") / "failed").exists()
    assert toy.states() == {"count": "cached", "double": "cached"}


@pytest.mark.parametrize("damage", ["truncate", "delete"])
def test_damaged_finished_file_is_detected_and_only_that_unit_redone(tmp_path, damage):
    toy = Toy(tmp_path)
    assert toy.run().ok
    f = toy.final("count") / "u1" / "value.txt"
    if damage == "truncate":
        f.write_text("a")
    else:
        f.unlink()
    assert toy.states()["count"] == "partial 3/4 (damaged: u1)"
    toy.reset_calls()
    res = toy.run()
    assert res.ok and res.get("alpha", "count").state == "done"
    assert toy.called("count") == ["u1"] and toy.called("double") == []
    assert f.read_text() == "a 21\n"


def test_damaged_partial_record_is_redone_and_verify_rehashes(tmp_path):
    toy = Toy(tmp_path)
    toy.run("stages.count.runtime.fail_units=[u3]")
    part = toy.stage_root("count") / next(p.name for p in toy.stage_root("count").iterdir())
    (part / "u0" / "sub" / "unit.txt").write_text("")  # truncated after its record was written
    (part / "u1" / "value.txt").write_text("a 99\n")  # same size, other bytes: only --verify can see it
    toy.reset_calls()
    toy.run("stages.count.runtime.fail_units=[u3]")
    assert toy.called("count") == ["u0", "u3"]
    toy.reset_calls()
    toy.run("stages.count.runtime.fail_units=[u3]", verify=True)
    assert toy.called("count") == ["u1", "u3"]
    assert (part / "u1" / "value.txt").read_text() == "a 21\n"


def test_verify_rehashes_finished_outputs(tmp_path):
    toy = Toy(tmp_path)
    toy.run()
    f = toy.final("double") / "u3" / "value.txt"
    f.write_text("999\n")  # same size as "122\n"
    toy.reset_calls()
    assert [o.state for o in toy.run().outcomes] == ["cached", "cached"]
    res = toy.run(verify=True)
    assert res.get("alpha", "double").state == "done" and toy.called("double") == ["u3"]
    assert f.read_text() == "122\n"


def test_status_states(tmp_path):
    toy = Toy(tmp_path)
    assert toy.states() == {"count": "missing", "double": "missing"}
    toy.run("stages.count.runtime.fail_units=[u0,u1]")
    assert toy.states() == {"count": "partial 2/4 (failed: u0, u1)", "double": "missing"}
    toy.run()
    assert toy.states() == {"count": "cached", "double": "cached"}
    # a stale cell says what changed since the folder on disk
    assert toy.states("stages.double.params.factor=3") == {"count": "cached", "double": "stale (factor: 2 -> 3)"}
    assert toy.states("stages.count.params.scale=3") == {
        "count": "stale (scale: 1 -> 3)",
        "double": "stale (input count changed)",
    }
    table = format_table(collect_status(toy.cfg()))
    assert table.splitlines()[0].split() == ["dataset", "count", "double"]
    assert table.splitlines()[2].split() == ["alpha", "cached", "cached"]


def test_dry_run_writes_nothing(tmp_path, caplog):
    toy = Toy(tmp_path)
    caplog.set_level("INFO")
    res = toy.run(dry_run=True)
    assert [o.state for o in res.outcomes] == ["would run", "would run"] and res.ok
    assert not toy.cache.exists() and toy.called("count") == []
    assert "count[alpha] would run 4 unit(s)" in caplog.text
    toy.run("stages.count.runtime.fail_units=[u1]")
    before = sorted(p.relative_to(toy.cache) for p in toy.cache.rglob("*"))
    res = toy.run(dry_run=True, force=True)
    assert [o.state for o in res.outcomes] == ["would run", "would run"]
    assert sorted(p.relative_to(toy.cache) for p in toy.cache.rglob("*")) == before


def test_shards_cover_every_unit_once_and_finalise(tmp_path):
    toy = Toy(tmp_path, n_units=5)
    r0 = toy.run(shard=(0, 2))
    assert r0.ok and r0.get("alpha", "count").state == "pending" and r0.get("alpha", "count").done == 3
    assert r0.get("alpha", "double").state == "pending"
    assert toy.states()["count"] == "partial 3/5"
    r1 = toy.run(shard=(1, 2))
    assert r1.get("alpha", "count").state == "done"
    assert toy.called("count") == ["u0", "u1", "u2", "u3", "u4"]  # each exactly once
    assert shard_units(["u0", "u1", "u2", "u3", "u4"], (0, 2)) == ["u0", "u2", "u4"]
    assert toy.states()["count"] == "cached"
    # forced shards redo only their own units and never wipe the other shard's finished ones
    toy.reset_calls()
    toy.run(shard=(1, 2), force=True, only=["count"])
    assert toy.called("count") == ["u1", "u3"] and toy.states()["count"] == "partial 2/5"
    toy.run(shard=(0, 2), force=True, only=["count"])
    assert toy.called("count") == ["u0", "u1", "u2", "u3", "u4"] and toy.states()["count"] == "cached"


def test_only_and_from_select_and_force(tmp_path):
    toy = Toy(tmp_path)
    res = toy.run(only=["count"])
    assert [(o.stage, o.state) for o in res.outcomes] == [("count", "done")]
    res = toy.run(only=["double"])
    assert [(o.stage, o.state) for o in res.outcomes] == [("double", "done")]
    toy.reset_calls()
    res = toy.run(from_="double")
    assert [(o.stage, o.state) for o in res.outcomes] == [("double", "done")] and toy.called("count") == []
    assert toy.called("double") == ["u0", "u1", "u2", "u3"]
    toy.reset_calls()
    toy.run(force=True)
    assert toy.called("count") == ["u0", "u1", "u2", "u3"] and len(toy.called("double")) == 4
    with pytest.raises(ValueError, match="unknown stage 'dubble'.*valid stages"):
        toy.run(only=["dubble"])


def test_workers_process_pool_gives_the_same_outputs(tmp_path):
    # `weighted` holds a lambda (not picklable): workers must find the spec through the registry module.
    a, b = Toy(tmp_path / "a", stages=("weighted",)), Toy(tmp_path / "b", stages=("weighted",))
    calls = f"stages.weighted.runtime.calls_dir={b.calls}"
    assert a.run().ok
    res = b.run(calls, workers=2)
    assert res.ok and b.called("weighted") == ["u0", "u1", "u2", "u3"]
    assert str(os.getpid()) not in {p.read_text() for p in b.calls.iterdir()}  # units ran in worker processes
    fa, fb = a.final("weighted"), b.final("weighted")
    # keys and unit digests differ (the raw copies have other mtimes) but every record's files and every output match
    for rel in ["units/u0.json", "units/u3.json"]:
        ra, rb = (json.loads((f / rel).read_text()) for f in (fa, fb))
        assert ra.pop("digest") != rb.pop("digest") and ra == rb
    assert (fa / "u2/value.txt").read_bytes() == (fb / "u2/value.txt").read_bytes()


def test_waiting_shards_finish_every_stage_in_one_pass(tmp_path, caplog):
    """--wait-shards: two shards running at once each wait at `count` for the other, then both go on to `double`;
    without it the first shard to finish stops there and the summary says to rerun."""
    import threading

    toy = Toy(tmp_path, n_units=4)
    results = {}

    def shard(i):
        results[i] = toy.run(shard=(i, 2), wait_shards=30.0, poll_s=0.05)

    threads = [threading.Thread(target=shard, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert toy.states() == {"count": "cached", "double": "cached"}
    assert toy.called("count") == toy.called("double") == ["u0", "u1", "u2", "u3"]  # each unit exactly once
    for r in results.values():
        assert {o.stage: o.state for o in r.outcomes}["double"] in ("done", "cached")

    # a shard alone cannot be waited for: it gives up at the deadline, pending, and the summary says what to do
    other = Toy(tmp_path / "alone", n_units=4)
    r = other.run(shard=(0, 2), wait_shards=0.2, poll_s=0.05)
    assert [o.state for o in r.outcomes] == ["pending", "pending"] and r.ok
    assert "still waiting for other shards after 0 s" in caplog.text
    assert "some stages wait for other shards" in summary(r, "python -m pipeline prepare --shard 0/2")[-1]


def test_an_unsharded_pending_stage_is_told_another_prepare_holds_it_not_other_shards(tmp_path):
    from pipeline.runner import PENDING, PrepareResult, StageOutcome

    pending = StageOutcome(dataset="alpha", stage="count", state=PENDING, total=3, done=3)
    pending.message = "3/3 done; another process is running or redoing a unit"
    cmd = "python -m pipeline prepare"
    alone = summary(PrepareResult(outcomes=[pending], cache_root=tmp_path), cmd)[-1]
    assert alone.startswith("another prepare of the same cache keys is running some units") and "shard" not in alone
    sharded = summary(PrepareResult(outcomes=[pending], cache_root=tmp_path, sharded=True), cmd + " --shard 0/2")[-1]
    assert sharded.startswith("some stages wait for other shards")
