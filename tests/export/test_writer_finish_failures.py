"""A run whose every frame was written but that could not be finished (a full disk at the closing files, an out=
that cannot be renamed aside) keeps its frames beside out= and says where, in one error naming out= and the cause."""

from __future__ import annotations

import errno
import json
import os

import pytest
from _gt_folder import gt_results, write_folder

import endo3r.export.staging as staging
import endo3r.export.writer as writer_module
from endo3r.export.writer import ResultWriter


@pytest.fixture(scope="module")
def clip():
    return gt_results()


def _siblings(out):
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def _written(clip, out):
    writer = ResultWriter(out, preview=False, fps=25.0)
    for r in clip:
        writer.add(r)
    return writer


def test_a_finished_run_that_cannot_replace_out_is_kept_whole(clip, tmp_path, monkeypatch):
    out = tmp_path / "out"
    write_folder(clip[:2], out)
    before = (out / "trajectory.txt").read_bytes()
    writer = _written(clip, out)
    real = os.rename

    def immutable(src, dst):  # what `chattr +i out` does to renaming it aside
        if str(src) == str(out.resolve()):
            raise PermissionError(errno.EPERM, "Operation not permitted", str(src), None, str(dst))
        return real(src, dst)

    monkeypatch.setattr(staging.os, "rename", immutable)
    with pytest.raises(PermissionError) as caught:
        writer.close()
    message = str(caught.value)
    (kept,) = _siblings(out)
    assert kept.startswith(".out.unfinished-") and writer.kept == tmp_path / kept
    assert "renaming it aside" in message and "not permitted" in message and str(tmp_path / kept) in message
    assert caught.value.errno == errno.EPERM
    assert (out / "trajectory.txt").read_bytes() == before  # the previous run is as it was
    assert json.loads((tmp_path / kept / "meta.json").read_text())["frames"] == 3  # the finished run, whole
    assert len((tmp_path / kept / "trajectory.txt").read_text().splitlines()) == 3


def test_a_full_disk_at_the_closing_files_keeps_the_frames_and_names_out(clip, tmp_path, monkeypatch):
    out = tmp_path / "out"
    writer = _written(clip, out)

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(writer_module, "write_ply", full)
    with pytest.raises(OSError) as caught:
        writer.close()
    message = str(caught.value)
    (kept,) = _siblings(out)
    assert caught.value.errno == errno.ENOSPC and not out.exists()
    assert message.startswith(f"{out}: ") and "no space is left" in message and "free space" in message
    assert f"its frames are kept in {tmp_path / kept}" in message
    assert sorted(p.name for p in (tmp_path / kept / "depth").iterdir()) == [
        f"{i:06d}.{e}" for i in range(3) for e in ("npy", "png")
    ]


def test_a_run_without_frames_leaves_nothing_behind(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="no frame was written"):
        ResultWriter(out, preview=False, fps=25.0).close()
    assert _siblings(out) == [] and not out.exists()


def test_a_stop_after_the_swap_leaves_the_run_in_place_not_kept_aside(clip, tmp_path, monkeypatch):
    """A Ctrl-C while the previous run is removed comes after the new one is out=: the writer says so (folder is
    out=, nothing kept beside it) and raises the stop again, so reconstruct does not report out= as it was."""
    out = tmp_path / "out"
    write_folder(clip[:2], out)
    writer = _written(clip, out)

    def interrupted_rmtree(path, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(staging.shutil, "rmtree", interrupted_rmtree)
    with pytest.raises(KeyboardInterrupt):
        writer.close()
    assert writer.folder == out and writer.kept is None
    assert json.loads((out / "meta.json").read_text())["frames"] == len(clip)
    assert not [s for s in _siblings(out) if ".unfinished-" in s]


def test_a_value_error_while_finishing_an_interrupted_run_keeps_its_frames(clip, tmp_path, monkeypatch):
    """Only close()'s own refusals give the run up: a ValueError from a closing file (write_ply refusing its
    arrays) leaves an interrupted live run's frames beside out=, as any other failure of close() does."""
    out = tmp_path / "out"
    writer = _written(clip, out)

    def refusing(*args, **kwargs):
        raise ValueError("write_ply: xyz and rgb differ in length")

    monkeypatch.setattr(writer_module, "write_ply", refusing)
    with pytest.raises(ValueError, match="write_ply"):
        writer.close(interrupted=True)
    (kept,) = _siblings(out)
    assert kept.startswith(".out.unfinished-") and writer.kept == tmp_path / kept and not out.exists()
    assert len((tmp_path / kept / "trajectory.txt").read_text().splitlines()) == len(clip)


def test_extra_naming_a_writer_entry_gives_the_run_up(clip, tmp_path):
    out = tmp_path / "out"
    writer = _written(clip, out)
    with pytest.raises(ValueError, match=r"\['frames'\] are the writer's own"):
        writer.close(extra={"frames": 1})
    assert _siblings(out) == [] and not out.exists() and writer.kept is None
