"""Per-unit reuse under concurrent prepares: a donor redone after it was found is not vouched for, a reader linking
out of an older key does not keep that key from being promoted, and status counts reuse as the dry run does.

The interleavings are made deterministic by running the "other prepare" from a hook in this process (flock locks
of different descriptors exclude each other within one process as between processes)."""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

from test_engine_run import Toy

import pipeline.runner as runner
import pipeline.units as units
from pipeline.manifest import UnitRecord, check_record, collect_unit_files, record_path
from pipeline.status import collect_status, reuse_notes
from pipeline.store import MANIFEST_NAME, lock_path, write_json_atomic
from pipeline.units import UnitLocks, claimed_elsewhere, release, try_claim, try_read


def _only(toy: Toy, stage: str, suffix: str) -> Path:
    (p,) = [p for p in toy.stage_root(stage).iterdir() if p.name.endswith(suffix) and not p.name.startswith(".")]
    return p


def _other_final(toy: Toy, stage: str, old: Path) -> Path:
    (p,) = [p for p in toy.stage_root(stage).iterdir() if "." not in p.name and p != old]
    return p


def _redo_same_size(unit_dir: Path) -> None:
    """What a process redoing the unit might leave: other bytes, the same sizes (the scan's size check passes)."""
    value = unit_dir / "value.txt"
    text = value.read_text()
    value.write_text(("b" if text[0] != "b" else "c") + text[1:])


def _hook_after_scan(monkeypatch, action) -> None:
    """Run `action(found)` right after the run's donor scan, before any unit is adopted."""
    orig = runner.find_donors

    def scan_then_act(dirs, wanted):
        found = orig(dirs, wanted)
        if found:
            action(found)
        return found

    monkeypatch.setattr(runner, "find_donors", scan_then_act)


def _assert_verifies(folder: Path, unit: str) -> None:
    rec, reason = check_record(folder, unit, rehash=True)
    assert rec is not None and reason is None


def test_a_partial_donor_redone_after_the_scan_is_not_reused(tmp_path, monkeypatch):
    toy = Toy(tmp_path, n_units=3)
    toy.run("stages.count.runtime.fail_units=[u2]", only=["count"])  # old key partial: u0, u1 recorded
    old = _only(toy, "count", ".partial")
    (toy.raw / "u2" / "f0.txt").write_text("77")  # new key; u0, u1 unchanged

    def redo_u0(found):
        assert sorted(found) == ["u0", "u1"]
        _redo_same_size(old / "u0")
        rec = found["u0"].record
        write_json_atomic(
            record_path(old, "u0"), UnitRecord("u0", collect_unit_files(old / "u0"), rec.info, rec.digest).to_dict()
        )

    _hook_after_scan(monkeypatch, redo_u0)
    toy.reset_calls()
    o = toy.run(only=["count"]).get("alpha", "count")
    assert o.state == "done" and o.reused == ["u1"] and o.ran == ["u0", "u2"]
    new = _other_final(toy, "count", old)
    _assert_verifies(new, "u0")
    assert (new / "u0" / "value.txt").read_text() == "a 1\n"  # u0 holds 0 and 1


def test_a_finished_donor_whose_manifest_was_replaced_is_rechecked(tmp_path, monkeypatch):
    toy = Toy(tmp_path, n_units=3)
    assert toy.run(only=["count"]).ok
    old = toy.final("count")
    (toy.raw / "u1" / "f0.txt").write_text("1000")

    def demote_redo_promote(found):
        # As if another prepare demoted the old folder, redid u0 there (same sizes, other bytes) and promoted it
        # again: a new manifest, u0's record changed, u2's not.
        assert sorted(found) == ["u0", "u2"]
        _redo_same_size(old / "u0")
        manifest = json.loads((old / MANIFEST_NAME).read_text())
        files = collect_unit_files(old / "u0")
        for u in manifest["units"]:
            if u["id"] == "u0":
                u["files"] = [{"path": f.path, "bytes": f.bytes, "sha256": f.sha256} for f in files]
        write_json_atomic(old / MANIFEST_NAME, manifest)

    _hook_after_scan(monkeypatch, demote_redo_promote)
    o = toy.run(only=["count"]).get("alpha", "count")
    assert o.state == "done" and o.reused == ["u2"] and o.ran == ["u0", "u1"]
    new = _other_final(toy, "count", old)
    for u in ("u0", "u2"):
        _assert_verifies(new, u)
    assert (new / "u0" / "value.txt").read_text() == "a 1\n"


def test_a_reader_does_not_keep_the_older_key_from_being_promoted(tmp_path, monkeypatch):
    toy = Toy(tmp_path, n_units=3)
    raw_b = tmp_path / "raw_b"
    shutil.copytree(toy.raw, raw_b)  # keeps mtimes: u0, u1 have the same digests under both roots
    (raw_b / "u2" / "f0.txt").write_text("77")
    toy.run("stages.count.runtime.fail_units=[u2]", only=["count"])  # key A partial: u0, u1 recorded, u2 failed
    part_a = _only(toy, "count", ".partial")
    finishing_a = []
    orig_link = units._link_or_copy

    def link_while_a_finishes(src, dst):
        if not finishing_a:
            # Prepare A' finishes key A (u2 succeeds now) while this prepare is linking u0 out of A's folder.
            finishing_a.append(toy.run(only=["count"]).get("alpha", "count"))
        orig_link(src, dst)

    monkeypatch.setattr(units, "_link_or_copy", link_while_a_finishes)
    res_b = toy.run(f"datasets.alpha.source.root={raw_b}", only=["count"])
    (a_outcome,) = finishing_a
    assert a_outcome.state == "done", a_outcome.message
    assert not part_a.exists() and (part_a.with_name(part_a.name.removesuffix(".partial")) / MANIFEST_NAME).is_file()
    # A's folder was renamed under the reader: its links failed, so it ran the units instead (nothing half-linked)
    o = res_b.get("alpha", "count")
    assert res_b.ok and o.state == "done" and o.ran == ["u0", "u1", "u2"] and o.reused == []
    new = _other_final(toy, "count", part_a.with_name(part_a.name.removesuffix(".partial")))
    for u in ("u0", "u1", "u2"):
        _assert_verifies(new, u)
    assert (new / "u2" / "value.txt").read_text() == "a 98\n"  # 77 + 21


def test_readers_and_writers_of_a_unit_lock(tmp_path):
    locks = UnitLocks(lock_path(tmp_path / "stage", "k" * 16))
    path = locks.unit("u0")
    r1, r2 = try_read(path), try_read(path)
    assert r1 is not None and r2 is not None  # readers share it
    assert claimed_elsewhere(locks, ["u0", "u1"]) == []  # readers are no claim; u1 was never locked
    assert try_claim(path) is None  # a writer without waiting
    t0 = time.monotonic()
    assert try_claim(path, wait_readers_s=0.2) is None  # readers outlasting the wait: given up, not hung
    assert time.monotonic() - t0 < 5
    release(r2)
    threading.Timer(0.2, release, args=(r1,)).start()
    w = try_claim(path, wait_readers_s=10.0)  # the last reader lets go during the wait
    assert w is not None
    assert claimed_elsewhere(locks, ["u0"]) == ["u0"] and try_read(path) is None
    t0 = time.monotonic()
    assert try_claim(path, wait_readers_s=10.0) is None  # a writer holding it ends the wait at once
    assert time.monotonic() - t0 < 5
    release(w)


def test_status_counts_reuse_after_an_interrupted_upstream_as_the_dry_run_does(tmp_path):
    toy = Toy(tmp_path, n_units=3)
    assert toy.run().ok
    (toy.raw / "u1" / "f0.txt").write_text("1000")
    toy.run("stages.count.runtime.fail_units=[u1]")  # interrupted: count's new key partial (u0, u2 reused)
    rows = {r.stage: r for r in collect_status(toy.cfg())}
    assert rows["count"].state == "partial" and rows["double"].state == "stale"
    dry = toy.run(dry_run=True).get("alpha", "double")
    assert rows["double"].reusable == dry.reused == ["u0", "u2"]
    assert reuse_notes(list(rows.values())) == [
        "double[alpha] is stale, but a prepare would reuse 2 of 3 units from older keys (their own inputs are "
        "unchanged) and run 1"
    ]
