"""Rendering into a shared synthetic root: `save_npz(replace=False)` never replaces a sequence already there (its
mtime is in every cache key built on it), `render_lock` lets one process at a time in, and its hidden lock file is no
raw file of any sequence."""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import os
import threading

import numpy as np
import pytest

from endo3r.data import synthetic
from endo3r.data.synthetic import RENDER_LOCK, SyntheticConfig, generate, load_npz, render_lock, save_npz


@pytest.fixture(scope="module")
def clips():
    """Two clips with different content (the second one's fps differs)."""
    a = generate(SyntheticConfig(num_frames=2, width=32, height=24, texture_face_px=16, vessel_trees=2, seed=1))
    return a, dataclasses.replace(a, fps=a.fps * 2)


def _state(path):
    st = os.stat(path)
    return path.read_bytes(), st.st_mtime_ns, st.st_ino


def test_keep_existing_leaves_the_first_file_untouched_and_no_temporaries(tmp_path, clips):
    first, second = clips
    path = save_npz(first, tmp_path / "sequence_0000.npz", replace=False)  # absent: written
    assert load_npz(path).fps == first.fps
    before = _state(path)
    assert save_npz(second, path, replace=False) == path
    assert _state(path) == before  # same bytes, mtime and inode: the fingerprint is unchanged
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sequence_0000.npz"]
    save_npz(second, path)  # the default (the CLI) still replaces
    assert load_npz(path).fps == second.fps
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sequence_0000.npz"]


def test_keep_existing_without_hard_links_falls_back_to_a_checked_rename(tmp_path, clips, monkeypatch):
    def no_link(src, dst):
        raise OSError(errno.EPERM, "hard links not supported")

    monkeypatch.setattr(synthetic.os, "link", no_link)
    first, second = clips
    path = save_npz(first, tmp_path / "s.npz", replace=False)
    before = _state(path)
    save_npz(second, path, replace=False)
    assert _state(path) == before and load_npz(path).fps == first.fps
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.npz"]


def test_render_lock_waits_for_the_holder(tmp_path):
    root = tmp_path / "raw"  # absent: the lock creates it
    entered = threading.Event()

    def other():
        with render_lock(root):
            entered.set()

    root.mkdir()
    fd = os.open(root / RENDER_LOCK, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # another open file description: conflicts as another process would
        t = threading.Thread(target=other)
        t.start()
        assert not entered.wait(0.5)
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
    assert entered.wait(10)
    t.join(10)
    with render_lock(tmp_path / "new" / "root"):  # a root that does not exist yet is created
        assert (tmp_path / "new" / "root" / RENDER_LOCK).is_file()


def test_the_lock_file_is_no_clip_and_leaves_the_raw_fingerprint_alone(tmp_path, clips):
    from pipeline.keys import fingerprint_source
    from stages import make_source

    root = tmp_path / "raw"
    save_npz(clips[0], root / "sequence_0000.npz")

    def fingerprint():
        source = make_source("synthetic", {"adapter": "synthetic_npz", "root": str(root)})
        units = source.units()
        return units, [p.name for u in units for p in source.files(u)], fingerprint_source(source, units)

    before = fingerprint()
    with render_lock(root):
        assert fingerprint() == before
    assert (root / RENDER_LOCK).is_file()
    assert fingerprint() == before == (["sequence_0000"], ["sequence_0000.npz"], before[2])
    np.testing.assert_array_equal(load_npz(root / "sequence_0000.npz").left, clips[0].left)
