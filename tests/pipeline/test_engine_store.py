"""Atomic writes: the final name only ever holds a complete file; a failed writer leaves nothing behind."""

from __future__ import annotations

import json

import pytest

from pipeline.store import atomic_write, check_unit_id, read_json, remove_tree, write_json_atomic


def test_atomic_write_replaces_only_on_success(tmp_path):
    target = tmp_path / "sub" / "data.h5"
    with atomic_write(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.endswith("data.h5") and tmp != target
        tmp.write_bytes(b"one")
        assert not target.exists()  # nothing under the final name before the block ends
    assert target.read_bytes() == b"one"
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_write(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"one" and sorted(p.name for p in target.parent.iterdir()) == ["data.h5"]


def test_atomic_write_without_a_file_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="did not create"):
        with atomic_write(tmp_path / "x.txt"):
            pass
    assert list(tmp_path.iterdir()) == []


def test_json_is_stable_and_nan_refused(tmp_path):
    write_json_atomic(tmp_path / "a.json", {"b": 1, "a": [1, 2]})
    write_json_atomic(tmp_path / "b.json", {"a": [1, 2], "b": 1})
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert read_json(tmp_path / "a.json") == {"a": [1, 2], "b": 1}
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "c.json", {"x": float("nan")})
    assert not (tmp_path / "c.json").exists()
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        read_json(tmp_path / "bad.json")
    assert json.loads((tmp_path / "a.json").read_text()) == {"a": [1, 2], "b": 1}


def test_remove_tree_and_unit_ids(tmp_path):
    d = tmp_path / "k" / "x"
    d.mkdir(parents=True)
    (d / "f").write_text("1")
    remove_tree(tmp_path / "k")
    assert list(tmp_path.iterdir()) == []
    check_unit_id("seq_01-a.b", "test")
    for bad in ["", "a/b", ".hidden", "units", "failed", " x"]:
        with pytest.raises(ValueError, match="cannot be a folder name"):
            check_unit_id(bad, "test")


def test_unit_files_and_their_folders_are_flushed_before_a_record_vouches_for_them(tmp_path, monkeypatch):
    import os

    import pipeline.manifest as manifest
    import pipeline.store as store

    unit = tmp_path / "u0"
    (unit / "sub").mkdir(parents=True)
    (unit / "a.txt").write_text("1")
    (unit / "sub" / "b.txt").write_text("22")
    flushed = []
    real_fsync = os.fsync

    def spy(fd):
        flushed.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    monkeypatch.setattr(store.os, "fsync", spy)
    entries = manifest.collect_unit_files(unit)
    assert [(e.path, e.bytes) for e in entries] == [("a.txt", 1), ("sub/b.txt", 2)]
    # a file's name lives in its folder: both folders must be flushed, not only the two files
    assert sorted(flushed) == sorted(str(p) for p in (unit, unit / "a.txt", unit / "sub", unit / "sub" / "b.txt"))
