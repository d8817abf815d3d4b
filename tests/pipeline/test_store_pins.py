"""What durability and the lock protocol rest on in pipeline/store.py: `atomic_write` fsyncs the file before it
renames it to its final name, `is_current` tells a lock file replaced under its name (gc unlinked it, a newcomer
made a fresh one) from the one a descriptor holds, and `other_keys` ignores hidden folders such as a `.trash-*`
leftover. Each keeps a power cut, a concurrent gc or an interrupted delete from making a stage look finished,
locked or stale when it is not."""

from __future__ import annotations

import os

from pipeline import store
from pipeline.store import StageDirs, atomic_write, is_current, open_lock_file


def test_atomic_write_fsyncs_the_file_before_renaming_it(tmp_path, monkeypatch):
    """The bytes must be durable before the final name points at them: a power cut after the rename must never
    leave an empty or truncated file under the final name (DESIGN.md: written to a temporary name, fsynced, renamed)."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.fstat(fd).st_ino))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", os.stat(src).st_ino))
        return real_replace(src, dst)

    monkeypatch.setattr(store.os, "fsync", fsync)
    monkeypatch.setattr(store.os, "replace", replace)
    with atomic_write(tmp_path / "out.bin") as tmp:
        tmp.write_bytes(b"payload")
    kinds = [k for k, _ in events]
    assert "replace" in kinds
    i = kinds.index("replace")
    ino = events[i][1]
    assert ("fsync", ino) in events[:i], f"the file was not fsynced before its rename: {events}"
    assert (tmp_path / "out.bin").read_bytes() == b"payload"


def test_is_current_is_false_for_a_lock_file_replaced_under_its_name(tmp_path):
    """gc unlinks lock files and a newcomer creates a fresh one under the same name (same filesystem, so the same
    st_dev): a descriptor of the old file must not count as current, or two processes hold 'the' lock at once."""
    path = tmp_path / "k.lock"
    fd = open_lock_file(path)
    try:
        assert is_current(fd, path)
        path.unlink()
        keep = open_lock_file(path)  # a new file under the name (its inode differs from fd's)
        try:
            assert not is_current(fd, path)
        finally:
            os.close(keep)
    finally:
        os.close(fd)


def test_other_keys_ignores_hidden_folders(tmp_path):
    """A `.trash-*` leftover of an interrupted delete (or any hidden folder) is not another key: counting it would
    show the stage as stale and make gc/status talk about a folder that is no key."""
    root = tmp_path / "ds" / "stage"
    dirs = StageDirs(root=root, key="a" * 64)
    (root / dirs.key16).mkdir(parents=True)
    (root / ".trash-0123abcd-bbbbbbbbbbbbbbbb").mkdir()
    (root / "cccccccccccccccc").mkdir()
    assert dirs.other_keys() == ["cccccccccccccccc"]


def test_first_few_keeps_a_long_list_to_one_line():
    from pipeline.store import first_few

    assert first_few(["a", "b"]) == "a, b"
    assert first_few(["a", "b", "c", "d", "e"]) == "a, b, c and 2 more"
    assert (
        first_few(["u1: x", "u2: y", "u3: z", "u4: w"], k=2, sep="; ", unit="unit(s)")
        == "u1: x; u2: y; and 2 more unit(s)"
    )
