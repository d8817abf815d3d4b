"""`python -m pipeline gc`: old keys are listed, deleted only with --yes; live keys, unknown datasets and what a
recorded `prepare` invocation (with overrides) reaches are kept."""

from __future__ import annotations

import os

import pytest
from test_engine_run import Toy

from pipeline.cli import main
from pipeline.gc import delete, find_garbage
from pipeline.history import HISTORY_NAME, history_path, read_history, record_invocation


def test_gc_lists_then_deletes_only_unreachable_keys(tmp_path, capsys):
    toy = Toy(tmp_path)
    toy.run("stages.count.params.scale=2")  # an old run
    toy.run()  # the current configs (scale 1)
    assert toy.states() == {"count": "cached", "double": "cached"}
    before = sorted(p.name for p in (toy.cache / "alpha" / "count").iterdir())
    assert len(before) == 2  # two keys of `count` (and two of `double`, which reads it)

    found = find_garbage(toy.cfg_dir)
    assert sorted(p.parent.name for p in found.folders) == ["count", "double"] and not found.skipped
    assert main(["gc", "--configs-dir", str(toy.cfg_dir)]) == 0
    assert "rerun with --yes" in capsys.readouterr().out
    assert sorted(p.name for p in (toy.cache / "alpha" / "count").iterdir()) == before  # listing deletes nothing

    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 0
    assert "deleted 2 folder(s)" in capsys.readouterr().out
    assert toy.states() == {"count": "cached", "double": "cached"}  # the live keys are untouched
    assert all(len(list((toy.cache / "alpha" / s).iterdir())) == 1 for s in ("count", "double"))
    # the deleted keys' lock files (the stage's and its per-unit ones) go with them; the live keys' stay
    for stage in ("count", "double"):
        locks = toy.cache / ".locks" / "alpha" / stage
        live = {p.name for p in (toy.cache / "alpha" / stage).iterdir()}
        assert {p.name.split(".")[0] for p in locks.iterdir()} <= live


def test_gc_keeps_a_dataset_whose_keys_cannot_be_computed(tmp_path):
    toy = Toy(tmp_path)
    toy.run("stages.count.params.scale=2")
    toy.run()
    # A second mix names a dataset whose raw folder is gone: its keys are unknown, so gc must not touch it.
    (toy.cfg_dir / "datasets" / "beta.yaml").write_text(
        f"name: beta\nsource: {{root: {tmp_path / 'missing'}}}\nstages: [count]\n"
    )
    (toy.cfg_dir / "mixes" / "other.yaml").write_text("datasets:\n  - {name: beta, weight: 1.0}\n")
    (toy.cache / "beta" / "count" / "0123456789abcdef").mkdir(parents=True)
    found = find_garbage(toy.cfg_dir)
    assert [s.split(" ")[0] for s in found.skipped] == ["beta"]
    assert all("beta" not in str(p) for p in found.folders) and len(found.folders) == 2


def test_gc_collects_the_leftovers_of_a_deletion_killed_midway(tmp_path, monkeypatch):
    """`remove_tree` renames to `.trash-*` first; a kill before its rmtree leaves that folder, which only gc sees."""
    import shutil

    from pipeline import store

    toy = Toy(tmp_path)
    toy.run()
    root = toy.cache / "alpha" / "count"
    (key,) = [p for p in root.iterdir() if not p.name.startswith(".")]
    unit = next(p for p in key.iterdir() if p.is_dir() and p.name not in ("units", "failed"))
    victim = root / "0000000000000000"
    shutil.copytree(key, victim)
    monkeypatch.setattr(store.shutil, "rmtree", lambda *a, **k: None)  # the kill, after the rename
    store.remove_tree(victim)
    store.remove_tree(unit)  # a unit folder of a live key, removed for a rerun
    monkeypatch.undo()
    trash = sorted(p for p in [*root.iterdir(), *key.iterdir()] if p.name.startswith(store.TRASH_PREFIX))
    assert len(trash) == 2
    found = find_garbage(toy.cfg_dir)
    assert sorted(found.folders) == trash  # nothing live, and the hidden trash is no longer invisible
    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 0
    assert not any(p.exists() for p in trash) and key.is_dir()


def _keys(root) -> set[str]:
    return {p.name for p in root.iterdir() if not p.name.startswith(".")}


def _prepare(toy: Toy, *args: str) -> None:
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir), *args]) == 0


def test_gc_keeps_what_prepare_with_overrides_wrote_until_the_configs_change(tmp_path, capsys):
    toy = Toy(tmp_path)
    _prepare(toy, "stages.count.params.scale=2")
    _prepare(toy)
    roots = [toy.stage_root(s) for s in ("count", "double")]
    old = {r: _keys(r) for r in roots}
    assert all(len(k) == 2 for k in old.values())  # the override's key and the plain one, per stage

    # Reruns (also with runtime flags), dry runs and a differently ordered mix= do not add lines.
    _prepare(toy, "--workers", "1", "stages.count.params.scale=2", "--only", "count", "--force")
    _prepare(toy, "mix=toy", "stages.count.params.scale=2")
    _prepare(toy, "--dry-run", "stages.count.params.tag=q")
    history = read_history(toy.cache)
    assert [(h.mix, h.overrides) for h in history] == [("toy", ("stages.count.params.scale=2",)), ("toy", ())]
    assert all(h.time.endswith("Z") for h in history)

    found = find_garbage(toy.cfg_dir)
    assert found.folders == [] and len(found.invocations) == 2
    capsys.readouterr()
    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 0
    out = capsys.readouterr().out
    assert "2 recorded invocation(s)" in out and "mix=toy stages.count.params.scale=2" in out
    assert "deleted 0 folder(s)" in out and {r: _keys(r) for r in roots} == old

    # A param default changes: every folder on disk is an old key now, but the recorded invocation's new key is live.
    (toy.cfg_dir / "stages" / "count.yaml").write_text("params:\n  scale: 1\n  tag: b\n")
    found = find_garbage(toy.cfg_dir)
    assert sorted(found.folders) == sorted(r / k for r in roots for k in old[r])
    toy.run("stages.count.params.scale=2")  # through the Python API: the keys an invocation would write today
    new = {r: _keys(r) - old[r] for r in roots}
    assert all(len(k) == 1 for k in new.values())
    assert sorted(find_garbage(toy.cfg_dir).folders) == sorted(r / k for r in roots for k in old[r])
    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 0
    assert {r: _keys(r) for r in roots} == new


def test_a_recorded_invocation_that_no_longer_composes_stops_gc(tmp_path, capsys, monkeypatch):
    import dataclasses

    import engine_toy

    toy = Toy(tmp_path)
    _prepare(toy, "stages.count.params.tag=z")
    toy.run("stages.count.params.scale=3")  # an unreachable key, which a failed gc must not delete
    before = _keys(toy.stage_root("count"))

    @dataclasses.dataclass
    class NoTag:
        scale: int = 1
        """Multiplier of the sum."""

    monkeypatch.setitem(engine_toy.STAGES, "count", dataclasses.replace(engine_toy.STAGES["count"], Params=NoTag))
    with pytest.raises(ValueError, match=r"line 1 \(mix=toy stages.count.params.tag=z\) no longer composes") as err:
        find_garbage(toy.cfg_dir)
    assert str(history_path(toy.cache)) in str(err.value) and "'tag'" in str(err.value)
    capsys.readouterr()
    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 2
    assert HISTORY_NAME in capsys.readouterr().err
    assert _keys(toy.stage_root("count")) == before

    # Deleting the line forgets the invocation: its folder and the scale=3 one are unreachable then.
    history_path(toy.cache).write_text("")
    assert len(find_garbage(toy.cfg_dir).folders) == 4


def test_a_damaged_history_line_stops_gc_naming_it(tmp_path):
    toy = Toy(tmp_path)
    record_invocation(toy.cache, "toy", [])
    with open(history_path(toy.cache), "a") as f:
        f.write('{"mix": "toy", "overr\n')
    with pytest.raises(ValueError, match=rf"{HISTORY_NAME}: line 2 is not valid JSON"):
        find_garbage(toy.cfg_dir)
    history_path(toy.cache).write_text('{"mix": "toy", "overrides": "scale=2"}\n')
    with pytest.raises(ValueError, match="line 1 is"):
        read_history(toy.cache)


def test_concurrent_records_leave_a_parseable_history_with_each_invocation_once(tmp_path, monkeypatch):
    import json
    import threading
    import time

    from pipeline import history

    read = history.read_history

    def slow_read(root):
        out = read(root)
        time.sleep(0.01)  # widen the window between the check and the append, where an unlocked writer races
        return out

    monkeypatch.setattr(history, "read_history", slow_read)
    n = 12
    start = threading.Barrier(2 * n)
    added: list[bool] = []

    def worker(overrides: list[str]) -> None:
        start.wait()
        added.append(record_invocation(tmp_path / "cache", "toy", overrides))

    threads = [threading.Thread(target=worker, args=([f"stages.count.params.scale={i}"],)) for i in range(n)]
    threads += [threading.Thread(target=worker, args=(["workers=2"],)) for _ in range(n)]  # one invocation, n times
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lines = history_path(tmp_path / "cache").read_text().splitlines()
    parsed = [json.loads(line) for line in lines]
    assert len(lines) == n + 1 and sorted(added) == [False] * (n - 1) + [True] * (n + 1)
    assert sorted(tuple(p["overrides"]) for p in parsed) == sorted(
        [(f"stages.count.params.scale={i}",) for i in range(n)] + [("workers=2",)]
    )


def test_gc_keeps_the_old_key_a_prepare_will_reuse_until_it_has_run(tmp_path, capsys):
    # one raw file touched gives every stage a new key; deleting the old folders then made the next prepare rerun
    # every unit instead of only the touched one
    toy = Toy(tmp_path)
    assert toy.run().ok
    f = toy.raw / "u1" / "f0.txt"
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
    found = find_garbage(toy.cfg_dir)
    assert found.folders == [] and sorted(p.parent.name for p in found.reusable) == ["count", "double"]
    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 0
    assert "kept (the next prepare reuses its unchanged units" in capsys.readouterr().out
    toy.reset_calls()
    assert toy.run().ok and toy.called("count") == ["u1"] and toy.called("double") == ["u1"]
    found = find_garbage(toy.cfg_dir)  # the new keys are finished: the old ones are garbage now
    assert found.reusable == [] and sorted(p.parent.name for p in found.folders) == ["count", "double"]
    # another param (not a raw change): no unit can be reused, so nothing is kept for it
    assert not find_garbage(toy.cfg_dir, ["stages.count.params.scale=3"]).reusable


def test_gc_keeps_an_interrupted_older_key_whose_intact_units_a_prepare_will_reuse(tmp_path):
    # a stopped prepare's .partial folder, then one raw file touched: gc deleted the partial and its intact units
    toy = Toy(tmp_path)
    assert not toy.run("stages.count.runtime.fail_units=[u3]").ok  # count stays partial, 3 of 4 units done
    f = toy.raw / "u1" / "f0.txt"
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
    found = find_garbage(toy.cfg_dir)
    assert [p.name for p in found.reusable if p.parent.name == "count"][0].endswith(".partial")
    assert not [p for p in found.folders if p.parent.name == "count"]
    delete(found)
    toy.reset_calls()
    assert toy.run().ok and toy.called("count") == ["u1", "u3"]  # u0, u2 taken from the interrupted key
