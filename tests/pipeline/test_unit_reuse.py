"""Per-unit reuse: a stage whose key changed takes each unit with an unchanged input digest from an older key's
folder (hard links) and runs only the changed units; the results equal a from-scratch run."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import engine_toy
import pytest
from test_engine_run import Toy

from pipeline.cli import main
from pipeline.gc import find_garbage
from pipeline.keys import raw_fingerprint, unit_digest
from pipeline.manifest import FileEntry, UnitRecord
from pipeline.runner import summary
from pipeline.status import collect_status, reuse_notes


def _toy(tmp_path: Path) -> Toy:
    return Toy(tmp_path, n_units=3)


def _change_unit(toy: Toy, unit: str = "u1") -> None:
    (toy.raw / unit / "f0.txt").write_text("1000")  # u1 held 10 and 11: a new value and a new size


def _tree(folder: Path) -> dict[str, tuple[int, int, bytes]]:
    """Relative path -> (size, mtime_ns, bytes) of every file under `folder`."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            st = p.stat()
            out[p.relative_to(folder).as_posix()] = (st.st_size, st.st_mtime_ns, p.read_bytes())
    return out


def _keys(toy: Toy, stage: str) -> list[Path]:
    return sorted(p for p in toy.stage_root(stage).iterdir() if not p.name.startswith("."))


def _new_final(toy: Toy, stage: str, old: Path) -> Path:
    (new,) = [p for p in _keys(toy, stage) if p != old and not p.name.endswith(".partial")]
    return new


def test_one_changed_unit_reruns_only_that_unit_and_matches_a_fresh_run(tmp_path):
    toy = _toy(tmp_path)
    assert toy.run().ok
    old_count, old_double = toy.final("count"), toy.final("double")
    before = _tree(old_count)
    _change_unit(toy)
    toy.reset_calls()
    res = toy.run()
    assert res.ok
    assert toy.called("count") == ["u1"] and toy.called("double") == ["u1"]
    for stage in ("count", "double"):
        o = res.get("alpha", stage)
        assert o.state == "done" and o.reused == ["u0", "u2"] and o.ran == ["u1"]
    line = "count[alpha]: 2 reused, 1 ran (units with unchanged inputs were taken from older keys)"
    assert line in summary(res, None)
    new_count = _new_final(toy, "count", old_count)
    # hard links: the reused files are the old inodes; the changed unit is new
    for u in ("u0", "u2"):
        for rel in ("value.txt", "sub/unit.txt"):
            assert os.stat(new_count / u / rel).st_ino == os.stat(old_count / u / rel).st_ino
    assert os.stat(new_count / "u1" / "value.txt").st_ino != os.stat(old_count / "u1" / "value.txt").st_ino
    # u1 now holds 1000 and 11: count 1011, double 2022
    assert (new_count / "u1" / "value.txt").read_text() == "a 1011\n"
    assert (_new_final(toy, "double", old_double) / "u1" / "value.txt").read_text() == "2022\n"
    assert _tree(old_count) == before  # the old folder is never modified

    # from scratch, same raw data, another cache root: byte-identical manifests (records, digests included)
    fresh = tmp_path / "fresh"
    toy.reset_calls()
    assert toy.run(f"cache_root={fresh}", reuse=False).ok
    assert toy.called("count") == ["u0", "u1", "u2"]
    for stage in ("count", "double"):
        mine = _new_final(toy, stage, old_count if stage == "count" else old_double)
        (theirs,) = [p for p in (fresh / "alpha" / stage).iterdir() if not p.name.startswith(".")]
        assert theirs.name == mine.name
        assert (theirs / "manifest.json").read_bytes() == (mine / "manifest.json").read_bytes()
        for u in ("u0", "u1", "u2"):  # same bytes (mtimes differ: the reused files are the old ones)
            assert {k: (v[0], v[2]) for k, v in _tree(theirs / u).items()} == {
                k: (v[0], v[2]) for k, v in _tree(mine / u).items()
            }
    records = json.loads((new_count / "manifest.json").read_text())["units"]
    assert all(len(r["digest"]) == 64 for r in records)


def test_a_param_change_reruns_every_unit(tmp_path):
    toy = _toy(tmp_path)
    assert toy.run().ok
    toy.reset_calls()
    res = toy.run("stages.count.params.scale=2")
    assert toy.called("count") == ["u0", "u1", "u2"] and toy.called("double") == ["u0", "u1", "u2"]
    assert res.get("alpha", "count").reused == [] and res.get("alpha", "double").reused == []
    toy.reset_calls()
    res = toy.run("stages.count.params.scale=2", "stages.double.params.factor=5")
    assert res.get("alpha", "count").state == "cached" and toy.called("double") == ["u0", "u1", "u2"]


def test_a_touched_raw_file_reruns_its_unit_downstream_too(tmp_path):
    toy = _toy(tmp_path)
    assert toy.run().ok
    f = toy.raw / "u1" / "f0.txt"
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # same bytes, new mtime: a changed input of u1
    toy.reset_calls()
    res = toy.run()
    # Merkle style: double's u1 follows count's u1 digest even though count's u1 came out byte-identical
    assert toy.called("count") == ["u1"] and toy.called("double") == ["u1"]
    assert res.get("alpha", "double").reused == ["u0", "u2"]


def test_a_downstream_unit_whose_upstream_changed_reruns(tmp_path):
    # only double reads count: count is cached under its key, double gets a new key from its factor, then one
    # upstream unit changes; double reruns that unit and reuses the others from the folder of factor=3
    toy = _toy(tmp_path)
    assert toy.run("stages.double.params.factor=3").ok
    assert toy.run().ok
    _change_unit(toy, "u2")
    toy.reset_calls()
    res = toy.run("stages.double.params.factor=3")
    assert toy.called("count") == ["u2"] and toy.called("double") == ["u2"]
    assert res.get("alpha", "double").reused == ["u0", "u1"]


def test_reuse_off_reruns_every_unit(tmp_path):
    toy = _toy(tmp_path)
    assert toy.run().ok
    _change_unit(toy)
    toy.reset_calls()
    res = toy.run(reuse=False)
    assert toy.called("count") == ["u0", "u1", "u2"] and res.get("alpha", "count").reused == []
    # the command-line switch
    _change_unit(toy, "u0")
    toy.reset_calls()
    argv = ["prepare", "--configs-dir", str(toy.cfg_dir), f"stages.count.runtime.calls_dir={toy.calls}"]
    assert main([*argv, "--no-reuse"]) == 0
    assert toy.called("count") == ["u0", "u1", "u2"]


def test_forced_stages_never_reuse(tmp_path):
    toy = _toy(tmp_path)
    assert toy.run().ok
    _change_unit(toy)
    toy.reset_calls()
    toy.run(force=True, only=["count"])
    assert toy.called("count") == ["u0", "u1", "u2"]


def test_a_damaged_old_unit_is_not_reused(tmp_path):
    toy = _toy(tmp_path)
    assert toy.run().ok
    old = toy.final("count")
    (old / "u0" / "value.txt").write_text("a 1\n\n")  # another size
    before = _tree(old)
    _change_unit(toy)
    toy.reset_calls()
    res = toy.run()
    assert toy.called("count") == ["u0", "u1"] and res.get("alpha", "count").reused == ["u2"]
    assert (_new_final(toy, "count", old) / "u0" / "value.txt").read_text() == "a 1\n"
    assert _tree(old) == before


def test_verify_rehashes_what_it_reuses(tmp_path):
    toy = _toy(tmp_path)
    assert toy.run().ok
    old = toy.final("count")
    (old / "u0" / "value.txt").write_text("a 9\n")  # the same size as "a 1\n": only a rehash sees it
    _change_unit(toy)
    toy.reset_calls()
    res = toy.run(verify=True)
    assert toy.called("count") == ["u0", "u1"] and res.get("alpha", "count").reused == ["u2"]
    new = _new_final(toy, "count", old)
    assert (new / "u0" / "value.txt").read_text() == "a 1\n"
    assert not (new / "u0.partial").exists() and sorted(p.name for p in (new / "u0").iterdir()) == ["sub", "value.txt"]


def test_intact_units_of_an_old_partial_folder_are_reused(tmp_path):
    toy = _toy(tmp_path)
    assert not toy.run("stages.count.runtime.fail_units=[u2]").ok  # old key: partial, u0 and u1 recorded
    (old,) = _keys(toy, "count")
    assert old.name.endswith(".partial")
    before = _tree(old)
    _change_unit(toy, "u2")
    toy.reset_calls()
    res = toy.run()
    assert res.ok and toy.called("count") == ["u2"] and res.get("alpha", "count").reused == ["u0", "u1"]
    assert _tree(old) == before


def test_a_copy_replaces_the_link_across_filesystems(tmp_path, monkeypatch):
    toy = _toy(tmp_path)
    assert toy.run().ok
    old = toy.final("count")
    _change_unit(toy)

    def no_link(src, dst, *a, **k):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(os, "link", no_link)
    toy.reset_calls()
    res = toy.run()
    assert toy.called("count") == ["u1"] and res.get("alpha", "count").reused == ["u0", "u2"]
    new = _new_final(toy, "count", old)
    assert os.stat(new / "u0" / "value.txt").st_ino != os.stat(old / "u0" / "value.txt").st_ino
    assert (new / "u0" / "value.txt").read_bytes() == (old / "u0" / "value.txt").read_bytes()
    assert not [p for p in new.rglob("*") if p.name.startswith(".tmp-")]


def test_dry_run_and_status_say_what_would_be_reused(tmp_path, capsys):
    toy = _toy(tmp_path)
    assert toy.run().ok
    _change_unit(toy)
    rows = collect_status(toy.cfg())
    assert {r.stage: r.reusable for r in rows} == {"count": ["u0", "u2"], "double": ["u0", "u2"]}
    assert reuse_notes(rows)[0] == (
        "count[alpha] is stale, but a prepare would reuse 2 of 3 units from older keys (their own inputs are "
        "unchanged) and run 1"
    )
    toy.reset_calls()
    res = toy.run(dry_run=True)
    assert [o.reused for o in res.outcomes] == [["u0", "u2"], ["u0", "u2"]] and toy.called("count") == []
    assert "double[alpha]: would reuse 2 of 3 unit(s) from older keys" in summary(res, None)
    assert len(_keys(toy, "count")) == 1  # nothing written
    capsys.readouterr()
    assert main(["status", "--configs-dir", str(toy.cfg_dir)]) == 0
    assert "note: double[alpha] is stale, but a prepare would reuse 2 of 3 units" in capsys.readouterr().out


def test_gc_counts_only_the_bytes_it_frees_and_reused_files_outlive_it(tmp_path):
    toy = _toy(tmp_path)
    assert toy.run().ok
    old = toy.final("count")
    _change_unit(toy)
    assert toy.run().ok
    new = _new_final(toy, "count", old)
    garbage = find_garbage(toy.cfg_dir)
    assert old in garbage.folders
    files = [p for f in garbage.folders for p in f.rglob("*") if p.is_file()]
    freed = sum(p.stat().st_size for p in files if p.stat().st_nlink == 1)  # the others stay linked in `new`
    assert freed < sum(p.stat().st_size for p in files)
    assert 0 < garbage.bytes() == freed
    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 0
    assert not old.exists() and (new / "u0" / "value.txt").read_text() == "a 1\n"
    toy.reset_calls()
    assert [o.state for o in toy.run().outcomes] == ["cached", "cached"]


def _digest(**changes) -> str:
    rec = UnitRecord(id="u0", files=(FileEntry(path="a.h5", bytes=3, sha256="0" * 64),), info={"n": 1})
    args = dict(
        stage="s",
        version=1,
        dataset="d",
        unit="u0",
        params={"k": 1},
        hashed_files={"w": "1" * 64},
        code=None,
        raw_files="2" * 64,
        raw_info={"adapter": "x"},
        upstream={"up": rec},
    )
    return unit_digest(**{**args, **changes})


def test_unit_digest_changes_with_each_ingredient():
    base = _digest()
    other_rec = UnitRecord(id="u0", files=(FileEntry(path="a.h5", bytes=3, sha256="f" * 64),), info={"n": 1})
    other_info = UnitRecord(id="u0", files=(FileEntry(path="a.h5", bytes=3, sha256="0" * 64),), info={"n": 2})
    with_digest = UnitRecord(id="u0", files=other_rec.files, info={"n": 1}, digest="6" * 64)
    other_digest = UnitRecord(id="u0", files=(), info={}, digest="7" * 64)
    changes = [
        {"stage": "t"},
        {"version": 2},
        {"dataset": "e"},
        {"unit": "u1"},
        {"params": {"k": 2}},
        {"hashed_files": {"w": "3" * 64}},
        {"code": {"m": "4" * 64}},
        {"raw_files": "5" * 64},
        {"raw_info": {"adapter": "y"}},
        {"upstream": {"up": other_rec}},
        {"upstream": {"up": other_info}},
        {"upstream": {"up": with_digest}},
        {"upstream": {"up": other_digest}},
    ]
    digests = [_digest(**c) for c in changes]
    assert len(set(digests)) == len(digests) and base not in digests
    assert _digest() == base  # pure: the same inputs give the same digest
    # an upstream record with a digest stands for its unit by that digest alone (not its files)
    same_digest = UnitRecord(id="u0", files=(), info={"x": 0}, digest="6" * 64)
    assert _digest(upstream={"up": same_digest}) == _digest(upstream={"up": with_digest})


def test_per_unit_raw_hashes_ignore_other_units(tmp_path):
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=1)
    src = engine_toy.FolderSource(str(raw))
    one = raw_fingerprint(src, src.units())
    # more units, one in a deeper folder: the dataset's common folder moves from raw/u0 up to raw
    (raw / "u1").mkdir()
    (raw / "u1" / "f0.txt").write_text("10")
    (raw / "u9" / "nested").mkdir(parents=True)
    (raw / "u9" / "nested" / "f.txt").write_text("7")
    more = raw_fingerprint(src, src.units())
    assert more.key != one.key and more.units["u0"] == one.units["u0"]
    assert set(more.units) == {"u0", "u1", "u9"} and len(set(more.units.values())) == 3
    (raw / "u1" / "f0.txt").write_text("11")  # same size, new mtime
    os.utime(raw / "u1" / "f0.txt", ns=(0, 10**9))
    changed = raw_fingerprint(src, src.units())
    assert changed.units["u1"] != more.units["u1"] and changed.units["u0"] == more.units["u0"]


@pytest.mark.parametrize("workers", [2])
def test_reuse_in_worker_processes(tmp_path, workers):
    toy = _toy(tmp_path)
    assert toy.run().ok
    old = toy.final("count")
    _change_unit(toy)
    toy.reset_calls()
    res = toy.run(workers=workers)
    assert toy.called("count") == ["u1"] and res.get("alpha", "count").reused == ["u0", "u2"]
    new = _new_final(toy, "count", old)
    assert os.stat(new / "u2" / "value.txt").st_ino == os.stat(old / "u2" / "value.txt").st_ino


def test_dry_run_behind_an_unfinished_input_counts_the_stages_own_intact_units(tmp_path):
    """`double` stopped at u1 (2 of 3 intact in its partial folder); then a damaged unit of the finished `count`
    makes count unfinished again: the dry run says double holds 2 and would run 1, as status does."""
    toy = _toy(tmp_path)
    assert not toy.run("stages.double.runtime.fail_units=[u1]").ok
    (toy.final("count") / "u0" / "value.txt").write_text("damaged, another size\n")
    toy.reset_calls()
    res = toy.run(dry_run=True, verify=True)
    assert res.get("alpha", "count").state == "would run"
    o = res.get("alpha", "double")
    assert o.state == "would run" and o.done == 2 and sorted(o.known) == ["u0", "u2"]
    assert toy.called("count") == [] and toy.called("double") == []
