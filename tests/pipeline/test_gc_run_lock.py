"""`gc --yes` while a `prepare` of an unreachable key is between two units, between its last unit and the
promotion, or busy with an earlier stage: the key folders it works on (and the finished inputs it reads) are kept
in use, the prepare finishes, and once it has ended gc deletes them and their lock files.

The prepare is an API call with an override (`scale=2`), so it is in no recorded history and gc, composing the toy
mix at `scale=1`, finds every folder of it unreachable. gc runs inside a hook of the same process: a flock taken on
another open file description conflicts exactly as another process's would.
"""

from __future__ import annotations

import fcntl
import os
import threading

from test_engine_run import Toy

import pipeline.runner as runner
from pipeline.gc import delete, find_garbage
from pipeline.runner import DONE
from pipeline.store import lock_path
from pipeline.units import UnitLocks, release, try_claim

SCALE = "stages.count.params.scale=2"


def _gc(toy: Toy):
    """What `gc --yes` does: (the folders it deleted, the `kept (in use)` lines)."""
    done = delete(find_garbage(toy.cfg_dir))
    return done.folders, done.in_use


def _keys(root) -> set[str]:
    return {p.name for p in root.iterdir() if not p.name.startswith(".")} if root.is_dir() else set()


def test_gc_between_two_units_keeps_the_partial_folder(tmp_path, monkeypatch):
    toy = Toy(tmp_path)
    seen = {}
    real = runner.execute_unit

    def unit_then_gc(task):
        result = real(task)
        if task.resolve_spec().name == "count" and task.unit == "u0":
            partial = task.partial
            seen["before"] = partial.is_dir()
            seen["deleted"], seen["in_use"] = _gc(toy)
            seen["after"] = partial.is_dir()
            seen["partial"] = partial
        return result

    monkeypatch.setattr(runner, "execute_unit", unit_then_gc)
    res = toy.run(SCALE)
    assert seen["before"] and seen["after"], seen
    assert seen["deleted"] == []
    held = f"{seen['partial']} (a prepare or a training is using this key"
    assert any(line.startswith(held) for line in seen["in_use"])
    assert res.ok and res.get("alpha", "count").state == DONE and res.get("alpha", "double").state == DONE
    assert toy.called("count") == ["u0", "u1", "u2", "u3"]  # nothing ran twice

    # the prepare has ended: its run locks are free, so gc deletes its folders and their lock files
    monkeypatch.setattr(runner, "execute_unit", real)
    finals = {s: toy.stage_root(s) / next(iter(_keys(toy.stage_root(s)))) for s in ("count", "double")}
    deleted, in_use = _gc(toy)
    assert sorted(deleted) == sorted(finals.values()) and in_use == []
    for folder in finals.values():
        assert not folder.exists()
        assert not UnitLocks(lock_path(folder.parent, folder.name)).run.exists()
        assert not lock_path(folder.parent, folder.name).exists()


def test_gc_between_the_last_unit_and_the_promotion_keeps_the_partial_folder(tmp_path, monkeypatch):
    toy = Toy(tmp_path, stages=("count",))
    seen = {}
    real = runner._finalise

    def gc_then_finalise(plan, units, seconds, opts):
        seen["deleted"], seen["in_use"] = _gc(toy)
        return real(plan, units, seconds, opts)

    monkeypatch.setattr(runner, "_finalise", gc_then_finalise)
    res = toy.run(SCALE)
    assert seen["deleted"] == [] and len(seen["in_use"]) == 1, seen
    assert res.ok and res.get("alpha", "count").state == DONE
    assert toy.called("count") == ["u0", "u1", "u2", "u3"]


def test_gc_while_an_earlier_stage_runs_keeps_the_later_stages_folders(tmp_path, monkeypatch):
    """A resumed run: `double` has 3 of 4 units from an interrupted attempt; while `count` is redone (a damaged
    unit), gc must neither delete `double`'s partial folder (its units would run again) nor `count`'s."""
    toy = Toy(tmp_path)
    assert toy.run(SCALE).ok
    double_final = toy.final("double")
    partial = double_final.with_name(double_final.name + ".partial")
    os.replace(double_final, partial)  # an interrupted attempt: no manifest, u3 without a record
    (partial / "manifest.json").unlink()
    (partial / "units" / "u3.json").unlink()
    (toy.final("count") / "u1" / "value.txt").write_text("damaged\n")  # count reruns u1 first
    toy.reset_calls()
    seen = {}
    real = runner.execute_unit

    def unit_then_gc(task):
        if task.resolve_spec().name == "count":
            seen["deleted"], seen["in_use"] = _gc(toy)
        return real(task)

    monkeypatch.setattr(runner, "execute_unit", unit_then_gc)
    res = toy.run(SCALE)
    assert seen["deleted"] == [], seen
    assert len(seen["in_use"]) == 2 and any(line.startswith(str(partial)) for line in seen["in_use"])
    assert res.ok and res.get("alpha", "double").state == DONE
    assert toy.called("count") == ["u1"] and toy.called("double") == ["u3"]


def test_two_shards_hold_the_run_lock_together_and_a_dry_run_takes_none(tmp_path, monkeypatch):
    """Shard 1 of a key runs its units while shard 0 is inside one (both hold the run lock shared: neither waits);
    a dry run takes no run lock (gc may lock it exclusive meanwhile)."""
    toy = Toy(tmp_path, stages=("count",))
    seen = {}
    real = runner.execute_unit

    def second_shard_inside(task):
        if task.unit == "u0":
            t = threading.Thread(target=lambda: seen.setdefault("other", toy.run(SCALE, shard=(1, 2))), daemon=True)
            t.start()
            t.join(20)
            seen["waited"] = t.is_alive()  # shard 1 blocked behind shard 0: the run lock serialises shards
        return real(task)

    monkeypatch.setattr(runner, "execute_unit", second_shard_inside)
    first = toy.run(SCALE, shard=(0, 2))
    assert seen["waited"] is False and seen["other"].get("alpha", "count").done == 2
    assert first.get("alpha", "count").state == DONE
    monkeypatch.setattr(runner, "execute_unit", real)

    real_would_run = runner._would_run
    probed = []

    def probe(plan, *args, **kw):
        fd = os.open(UnitLocks(plan.dirs.lock).run, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises BlockingIOError if the dry run held it
            probed.append(plan.label)
        finally:
            os.close(fd)
        return real_would_run(plan, *args, **kw)

    monkeypatch.setattr(runner, "_would_run", probe)
    toy.run("stages.count.params.scale=3", dry_run=True)
    assert probed == ["count[alpha]"]


def test_a_held_run_lock_keeps_the_folder_and_its_lock_file(tmp_path):
    """Another process's prepare (a shared hold of the key's run lock) keeps the folder, and the lock file it holds
    is not unlinked; its release lets the next gc delete both."""
    toy = Toy(tmp_path, stages=("count",))
    toy.run(SCALE)
    toy.run()
    (old,) = find_garbage(toy.cfg_dir).folders
    run = UnitLocks(lock_path(old.parent, old.name)).run
    fd = os.open(run, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    try:
        deleted, in_use = _gc(toy)
        assert deleted == [] and in_use == [f"{old} (a prepare or a training is using this key: {run} is held)"]
        assert old.is_dir() and run.exists()
    finally:
        os.close(fd)
    deleted, in_use = _gc(toy)
    assert deleted == [old] and in_use == [] and not run.exists() and not old.exists()


def test_every_datasets_run_locks_are_released_when_prepare_returns(tmp_path):
    # with --force, a later name in the loop once shadowed the list of held locks: datasets after the first kept theirs
    toy = Toy(tmp_path)
    datasets = toy.cfg_dir / "datasets"
    (datasets / "beta.yaml").write_text((datasets / "alpha.yaml").read_text().replace("alpha", "beta"))
    (toy.cfg_dir / "mixes" / "toy.yaml").write_text(
        "datasets:\n  - {name: alpha, weight: 0.5}\n  - {name: beta, weight: 0.5}\n"
    )
    toy.run()
    assert toy.run(force=True).ok
    stage_locks = sorted((toy.cache / ".locks").glob("*/*/*.lock"))
    assert {p.parts[-3] for p in stage_locks} == {"alpha", "beta"}
    for lock in stage_locks:
        fd = try_claim(UnitLocks(lock).run)
        assert fd is not None, f"{UnitLocks(lock).run} is still held after prepare returned"
        release(fd)
