"""Review findings 1, 5, 7: gc recomposes a recorded prepare with its own configs folder and leaves folders other
processes hold alone; a damaged history line only warns a prepare; a read-only cache fails in one line."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import threading
import time

import engine_toy
import pytest
from test_engine_run import Toy

from pipeline.cli import main
from pipeline.gc import find_garbage
from pipeline.history import history_path, read_history, scan_history
from pipeline.store import folder_lock, is_current, lock_path
from pipeline.units import UnitLocks


def _keys(root) -> set[str]:
    return {p.name for p in root.iterdir() if not p.name.startswith(".")}


def _my_configs(toy: Toy, tmp_path, scale: int = 2):
    """A copy of the toy's configs with `count`'s scale edited (what `endo3r configs --copy` is for)."""
    mine = tmp_path / "my_configs"
    shutil.copytree(toy.cfg_dir, mine)
    (mine / "stages" / "count.yaml").write_text(f"params:\n  scale: {scale}\nruntime:\n  batch_size: 1\n")
    return mine


def test_gc_keeps_what_a_prepare_with_another_configs_folder_wrote(tmp_path, monkeypatch, capsys):
    toy = Toy(tmp_path)
    mine = _my_configs(toy, tmp_path)
    monkeypatch.chdir(tmp_path)  # a relative --configs-dir is recorded absolute
    assert main(["prepare", "--configs-dir", "my_configs"]) == 0
    (inv,) = read_history(toy.cache)
    assert inv.configs_dir == str(mine)
    written = {s: _keys(toy.stage_root(s)) for s in ("count", "double")}

    assert main(["gc", "--yes", "--configs-dir", str(toy.cfg_dir)]) == 0  # the clone's configs (scale 1)
    assert f"configs {mine}" in capsys.readouterr().out
    assert {s: _keys(toy.stage_root(s)) for s in ("count", "double")} == written  # nothing of it deleted

    toy.run()  # the clone's own keys: now both keys of each stage exist and both are reached
    assert not find_garbage(toy.cfg_dir).folders
    # an older line without configs_dir composes with gc's configs folder, as before: its scale-2 keys go
    line = {k: v for k, v in json.loads(history_path(toy.cache).read_text()).items() if k != "configs_dir"}
    history_path(toy.cache).write_text(json.dumps(line) + "\n")
    assert sorted(p.parent.name for p in find_garbage(toy.cfg_dir).folders) == ["count", "double"]


def test_gc_refuses_while_a_recorded_configs_folder_is_gone(tmp_path, capsys):
    toy = Toy(tmp_path)
    mine = _my_configs(toy, tmp_path)
    assert main(["prepare", "--configs-dir", str(mine)]) == 0
    toy.run("stages.count.params.scale=3")  # an unreachable old key, which gc would delete otherwise
    before = {s: _keys(toy.stage_root(s)) for s in ("count", "double")}
    shutil.rmtree(mine)
    capsys.readouterr()
    assert main(["gc", "--yes", "--configs-dir", str(toy.cfg_dir)]) == 2
    err = capsys.readouterr().err
    assert str(mine) in err and "line 1" in err and "no longer exists" in err
    assert {s: _keys(toy.stage_root(s)) for s in ("count", "double")} == before


def _hold(path, op=fcntl.LOCK_EX):
    """Another holder of a lock file (a separate open file description conflicts even within this process)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, op | fcntl.LOCK_NB)
    return fd


def test_gc_leaves_folders_whose_units_or_stage_lock_are_held(tmp_path, capsys):
    toy = Toy(tmp_path)
    toy.run("stages.count.params.scale=2")
    toy.run()
    (old_count,) = [p for p in find_garbage(toy.cfg_dir).folders if p.parent.name == "count"]
    (old_double,) = [p for p in find_garbage(toy.cfg_dir).folders if p.parent.name == "double"]
    unit_lock = UnitLocks(lock_path(old_count.parent, old_count.name)).unit("u1")
    assert unit_lock.is_file()  # the earlier run claimed it there
    unit_fd = _hold(unit_lock)  # a prepare computing u1 of the old key
    stage_fd = _hold(lock_path(old_double.parent, old_double.name))  # a prepare promoting the old double key
    try:
        assert main(["gc", "--yes", "--configs-dir", str(toy.cfg_dir)]) == 0
        out = capsys.readouterr().out
        assert old_count.is_dir() and old_double.is_dir()
        assert f"kept (in use): {old_count} (another process holds 1 of its unit(s): u1)" in out
        assert f"kept (in use): {old_double} (another process holds its stage lock" in out
        assert "deleted 0 of 2 folder(s)" in out
        assert unit_lock.exists()  # a lock file someone holds is never unlinked
    finally:
        os.close(unit_fd)
        os.close(stage_fd)
    assert main(["gc", "--yes", "--configs-dir", str(toy.cfg_dir)]) == 0
    assert "deleted 2 folder(s)" in capsys.readouterr().out
    assert not old_count.exists() and not old_double.exists() and not unit_lock.exists()
    assert toy.states() == {"count": "cached", "double": "cached"}


def test_folder_lock_waiter_relocks_a_file_unlinked_meanwhile(tmp_path):
    """gc unlinks a lock file it holds; a process that was waiting on it must lock the file its name has now."""
    path = tmp_path / "locks" / "k.lock"
    first = _hold(path)
    got = {}

    def waiter():
        with folder_lock(path):
            got["current"] = os.path.exists(path)
            try:  # a newcomer must be excluded while the waiter holds the lock
                probe = _hold(path)
            except BlockingIOError:
                got["excluded"] = True
            else:
                os.close(probe)
                got["excluded"] = False

    t = threading.Thread(target=waiter)
    t.start()
    time.sleep(0.3)  # the waiter is blocked in flock on the first file
    path.unlink()
    os.close(first)
    t.join(10)
    assert not t.is_alive() and got == {"current": True, "excluded": True}
    fd = _hold(path)
    assert is_current(fd, path)
    os.close(fd)


def test_damaged_history_line_warns_a_prepare_but_stops_gc(tmp_path, capsys, caplog):
    toy = Toy(tmp_path)
    cli = ["--configs-dir", str(toy.cfg_dir)]
    assert main(["prepare", *cli]) == 0
    path = history_path(toy.cache)
    path.write_text(path.read_text() + '{"mix": "toy", "overr')  # a write cut short, no newline
    capsys.readouterr()
    assert main(["prepare", *cli, "stages.count.params.scale=2"]) == 0
    assert f"warning: {path}: line 2 is not valid JSON" in caplog.text and "gc refuses" in caplog.text
    found, damaged = scan_history(toy.cache)
    assert [inv.line for inv in found] == [1, 3] and found[1].overrides == ("stages.count.params.scale=2",)
    assert len(damaged) == 1 and "line 2" in damaged[0]
    assert toy.states("stages.count.params.scale=2") == {"count": "cached", "double": "cached"}
    assert main(["gc", "--yes", *cli]) == 2
    assert f"{path}: line 2 is not valid JSON" in capsys.readouterr().err
    assert len(_keys(toy.stage_root("count"))) == 2  # nothing deleted


def _read_only(monkeypatch, root, code=errno.EACCES):
    """Every write below `root` is refused, as for a user without write access to it (EACCES: PermissionError) or
    on a read-only mount (EROFS: a plain OSError)."""
    real_open, real_mkdir = os.open, os.mkdir
    writes = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND

    def refuse(path):
        raise OSError(code, os.strerror(code), str(path))  # OSError(EACCES, ...) is a PermissionError

    def fake_open(path, flags, *a, **k):
        if str(path).startswith(str(root)) and flags & writes:
            refuse(path)
        return real_open(path, flags, *a, **k)

    def fake_mkdir(path, *a, **k):
        if str(path).startswith(str(root)) and not os.path.isdir(path):
            refuse(path)
        return real_mkdir(path, *a, **k)

    monkeypatch.setattr(os, "open", fake_open)
    monkeypatch.setattr(os, "mkdir", fake_mkdir)


@pytest.mark.parametrize("code", [errno.EACCES, errno.EROFS])
def test_read_only_cache_cached_prepare_warns_and_exits_0(tmp_path, monkeypatch, caplog, code):
    toy = Toy(tmp_path)
    cli = ["--configs-dir", str(toy.cfg_dir)]
    assert main(["prepare", *cli]) == 0
    history_path(toy.cache).unlink()  # so this prepare has a line to record
    caplog.clear()
    _read_only(monkeypatch, toy.cache, code)
    assert main(["prepare", *cli]) == 0
    assert f"could not be recorded in {history_path(toy.cache)}" in caplog.text and "up to date" in caplog.text
    said = "read-only file system at" if code == errno.EROFS else "permission denied on"
    assert f"({said} " in caplog.text


@pytest.mark.parametrize(
    ("code", "said"), [(errno.EACCES, "permission denied on"), (errno.EROFS, "read-only file system at")]
)
def test_read_only_cache_with_work_fails_in_one_line(tmp_path, monkeypatch, capsys, code, said):
    toy = Toy(tmp_path)
    cli = ["--configs-dir", str(toy.cfg_dir)]
    assert main(["prepare", *cli]) == 0
    shutil.rmtree(toy.final("double"))
    capsys.readouterr()
    _read_only(monkeypatch, toy.cache, code)
    assert main(["prepare", *cli]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"python -m pipeline prepare: error: {said} {toy.cache}")
    assert "cache_root=" in err[0] and "Traceback" not in err[0]


def test_a_unit_claim_on_a_lock_file_unlinked_meanwhile_takes_the_file_of_that_name(tmp_path, monkeypatch):
    """gc unlinks a lock file between a claimer's open and its flock: the claim must hold the file the name has now,
    or a second claimer would lock the new file and both would run the unit."""
    import pipeline.units as units

    path = tmp_path / "locks" / "u0.lock"
    opened = []
    real_open = units.open_lock_file

    def open_then_unlinked(p):
        fd = real_open(p)
        if not opened:  # the first open: its file is unlinked before the flock, as gc would
            os.unlink(p)
        opened.append(fd)
        return fd

    monkeypatch.setattr(units, "open_lock_file", open_then_unlinked)
    fd = units._flock_nb(path, fcntl.LOCK_EX)
    assert fd is not None and len(opened) == 2 and is_current(fd, path)
    monkeypatch.setattr(units, "open_lock_file", real_open)
    assert units._flock_nb(path, fcntl.LOCK_EX) is None  # a second claimer is excluded by the held lock
    os.close(fd)


def test_a_prepare_that_plans_no_dataset_is_not_recorded_for_gc(tmp_path, capsys):
    # it wrote nothing to keep: a line would only make gc compose a failing invocation forever
    toy = Toy(tmp_path)
    shutil.rmtree(toy.raw)
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir)]) == 1
    assert "cannot be planned" in capsys.readouterr().out
    assert not history_path(toy.cache).exists()
    engine_toy.write_raw(toy.raw, n_units=4)
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir)]) == 0
    (inv,) = read_history(toy.cache)
    assert inv.configs_dir == str(toy.cfg_dir)
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir), "--dry-run"]) == 0  # a dry run writes no line either
    assert len(read_history(toy.cache)) == 1
