"""A Ctrl-C / SIGTERM around `StagedFolder.commit`'s swap, and an output folder that cannot be created: the run in
place is recorded as such and the stop still ends the command; an unwritable folder exits 1, as the README says."""

from __future__ import annotations

import errno
import os

import pytest

from endo3r.export import staging
from endo3r.export.staging import RUN, StagedFolder
from endo3r.options import run_cli
from pipeline.stop import Terminated


def _run(final, text):
    staged = StagedFolder(final)
    (staged.path / "meta.json").write_text(text)
    return staged


def _everything_run(rel, kind):
    return RUN


def test_an_output_folder_that_cannot_be_created_exits_1(tmp_path, monkeypatch, capsys):
    real_mkdir = os.mkdir

    def refusing_mkdir(path, *args, **kwargs):
        if ".partial-" in os.fspath(path):  # an immutable parent: EPERM, not EACCES
            raise PermissionError(errno.EPERM, "Operation not permitted", os.fspath(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", refusing_mkdir)
    status = run_cli(lambda argv: StagedFolder(tmp_path / "out"), "endo3r.test", [])
    assert status == 1
    assert "must be writable" in capsys.readouterr().err


@pytest.mark.parametrize("stop", [KeyboardInterrupt, Terminated])
def test_a_stop_while_removing_the_previous_run_is_raised_with_the_new_run_in_place(tmp_path, monkeypatch, stop):
    final = tmp_path / "out"
    _run(final, "old").commit(_everything_run)
    staged = _run(final, "new")

    def interrupted_rmtree(path, *args, **kwargs):
        raise stop()

    monkeypatch.setattr(staging.shutil, "rmtree", interrupted_rmtree)
    with pytest.raises(stop):
        staged.commit(_everything_run)
    assert (final / "meta.json").read_text() == "new"
    assert staged.in_place
    assert staged.keep_unfinished() is None  # nothing left to keep: the caller must not report out= as it was
    assert not staged._fd  # the lock was released before the stop was raised again


@pytest.mark.parametrize("previous", [True, False])
def test_a_stop_right_after_the_swap_leaves_the_run_recorded_in_place(tmp_path, monkeypatch, previous):
    final = tmp_path / "out"
    if previous:
        _run(final, "old").commit(_everything_run)
    staged = _run(final, "new")
    real_rename = os.rename

    def rename_then_signal(src, dst, *args, **kwargs):
        real_rename(src, dst, *args, **kwargs)
        if os.fspath(src) == os.fspath(staged.path):  # the signal lands as the rename into place returns
            raise KeyboardInterrupt

    monkeypatch.setattr(staging.os, "rename", rename_then_signal)
    with pytest.raises(KeyboardInterrupt):
        staged.commit(_everything_run)
    monkeypatch.undo()
    assert (final / "meta.json").read_text() == "new"
    assert staged.in_place
    assert staged.keep_unfinished() is None
    assert not staged._fd
    # the next run into it tidies what the stop left (the previous run, set aside)
    StagedFolder(final).discard()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
