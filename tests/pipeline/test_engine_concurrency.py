"""Shards that share one cache folder: concurrent finalisation and reopening of a damaged finished folder."""

from __future__ import annotations

import threading

from test_engine_run import Toy

import pipeline.runner as runner
from pipeline.keys import FileHashCache
from pipeline.plan import load_final, plan_dataset
from pipeline.store import MANIFEST_NAME, TMP_PREFIX, atomic_write, dump_json


def _plan(toy: Toy, stage: str = "count"):
    cfg = toy.cfg()
    dplan = plan_dataset(cfg, cfg.datasets["alpha"], FileHashCache(toy.cache / "h.json", readonly=True))
    return dplan, dplan.stages[stage]


def test_two_shards_finalising_at_once_neither_crashes_nor_corrupts(tmp_path, monkeypatch):
    toy = Toy(tmp_path)
    # Both shards' units are finished but neither has finalised yet (as when they end at the same moment).
    for shard in ((0, 2), (1, 2)):
        monkeypatch.setattr(runner, "_finalise", lambda *a, **k: False)
        toy.run(shard=shard, only=["count"])
    monkeypatch.undo()
    dplan, plan = _plan(toy)
    assert not plan.dirs.final.exists() and plan.dirs.partial.is_dir()

    first_in, second_done = threading.Event(), threading.Event()
    real_write = runner.write_json_atomic
    first = {}

    def slow_manifest(path, obj):
        # The first finaliser pauses with its manifest half-written under a temporary name.
        if path.name == MANIFEST_NAME and threading.current_thread() is first.get("thread"):
            with atomic_write(path) as tmp:
                tmp.write_text(dump_json(obj)[:10])
                first_in.set()
                second_done.wait(timeout=1.0)  # without the lock the second one finishes meanwhile
                tmp.write_text(dump_json(obj))
        else:
            real_write(path, obj)

    monkeypatch.setattr(runner, "write_json_atomic", slow_manifest)
    errors, results = [], {}

    def finalise(name):
        try:
            results[name] = runner._finalise(plan, dplan.units, 0.0, runner.RunOptions())
        except Exception as e:  # noqa: BLE001 - collected and asserted on below
            errors.append(f"{name}: {type(e).__name__}: {e}")
        finally:
            if name == "second":
                second_done.set()

    a = threading.Thread(target=finalise, args=("first",))
    first["thread"] = a
    a.start()
    assert first_in.wait(timeout=10)
    b = threading.Thread(target=finalise, args=("second",))
    b.start()
    a.join(timeout=20)
    b.join(timeout=20)
    assert errors == [] and results == {"first": True, "second": True}
    records = load_final(plan)
    assert records is not None and sorted(records) == dplan.units
    assert not plan.dirs.partial.exists()
    assert not [p for p in plan.dirs.final.rglob("*") if p.name.startswith(TMP_PREFIX)]
    assert toy.states()["count"] == "cached"


def test_a_second_shard_reopening_a_damaged_final_keeps_the_intact_units(tmp_path):
    toy = Toy(tmp_path)
    assert toy.run(only=["count"]).ok
    dplan, plan = _plan(toy)
    (plan.dirs.final / "u1" / "value.txt").unlink()
    bad = {"u1": "value.txt is missing"}
    # Both shards saw the damage before either reopened the folder.
    runner._demote_final(plan, bad)
    runner._demote_final(plan, bad)
    kept = sorted(p.stem for p in (plan.dirs.partial / "units").glob("*.json"))
    assert kept == ["u0", "u2", "u3"]
    toy.reset_calls()
    assert toy.run(only=["count"]).ok and toy.called("count") == ["u1"]


def test_finalise_under_a_vanished_record_reports_pending(tmp_path, monkeypatch):
    toy = Toy(tmp_path)
    dplan, plan = _plan(toy)
    monkeypatch.setattr(runner, "_finalise", lambda *a, **k: False)
    toy.run(only=["count"])
    monkeypatch.undo()
    (plan.dirs.partial / "units" / "u2.json").unlink()  # another shard dropped it as damaged meanwhile
    assert runner._finalise(plan, dplan.units, 0.0, runner.RunOptions()) is False
    assert not plan.dirs.final.exists()
    assert not (plan.dirs.partial / MANIFEST_NAME).exists()
    res = toy.run(only=["count"])
    assert res.ok and res.get("alpha", "count").state == "done"


def test_a_shard_starting_as_another_promotes_does_not_recreate_the_partial_folder(tmp_path):
    toy = Toy(tmp_path)
    dplan, plan = _plan(toy)
    assert toy.run(only=["count"]).ok
    # This shard looked for the finished folder just before the other one renamed partial -> final.
    assert runner._ensure_partial(plan) is False
    assert not plan.dirs.partial.exists() and toy.states()["count"] == "cached"
