"""What `gc` promises and deletes: the bytes it says it would free count a hard-linked file only when all its
links go (a unit reused by a newer key shares its files), and deleting one folder of a key keeps the key's lock
files while its other folder (finished or partial) is still there. Either mistake makes `gc` report space it will
not free, or leaves a folder unguarded by its lock."""

from __future__ import annotations

import os

from pipeline.gc import Garbage, _delete_key_folder
from pipeline.store import lock_path


def test_bytes_counts_a_hard_linked_file_only_when_all_its_links_go(tmp_path):
    """A unit reused by a newer key is hard-linked into it: deleting the old folder frees none of those bytes, so
    `gc` must not promise them (it prints 'would free N bytes')."""
    old, new = tmp_path / "old", tmp_path / "new"
    old.mkdir(), new.mkdir()
    (old / "shared.bin").write_bytes(b"x" * 1000)
    os.link(old / "shared.bin", new / "shared.bin")
    (old / "own.bin").write_bytes(b"y" * 10)
    assert Garbage(folders=[old]).bytes() == 10
    assert Garbage(folders=[old, new]).bytes() == 1010


def test_lock_files_stay_while_the_other_folder_of_the_key_exists(tmp_path):
    """A key's lock files guard both its finished and its partial folder: deleting one of them must leave the
    lock files for the one still there (they go only with the last folder of the key)."""
    root = tmp_path / "cache" / "ds" / "stage"
    key16 = "a" * 16
    (root / key16).mkdir(parents=True)
    (root / f"{key16}.partial").mkdir()
    assert _delete_key_folder(root / key16) == ""
    assert not (root / key16).exists()
    assert lock_path(root, key16).exists(), "the lock file went while the partial folder is still there"
    assert _delete_key_folder(root / f"{key16}.partial") == ""
    assert not lock_path(root, key16).exists()
