"""A unit that crashes the prepare process under --workers 1 (segfault, OOM kill) stops the other units once only.

Each unit run in the prepare process leaves a started marker beside its lock while it runs; the next prepare runs
the units a dead process left marked after all the others, isolated in a worker process."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import engine_toy
import pytest

from pipeline.config import compose
from pipeline.gc import delete, find_garbage
from pipeline.runner import FAILED, PENDING, RunOptions, prepare
from pipeline.units import STARTED_SUFFIX, UnitLocks, mark_started, release, try_claim

REPO = Path(__file__).resolve().parents[2]
TOYS = Path(__file__).resolve().parent
ISOLATED = "running it isolated in a worker process"


def _configs(tmp_path: Path) -> Path:
    raw = tmp_path / "raw"
    if not raw.is_dir():  # written once: rewriting it would give new mtimes, hence new keys
        engine_toy.write_raw(raw, n_units=4)
    return engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache", ("crashy",), "crash_toy")


def _cfg(tmp_path: Path, *overrides):
    return compose(_configs(tmp_path), [f"stages.crashy.runtime.main_pid={os.getpid()}", *overrides])


def _prepare_subprocess(tmp_path: Path, *overrides: str) -> tuple[subprocess.CompletedProcess, int]:
    """`python -m pipeline prepare --workers 1` on the crash toy in a child process: (its result, its pid)."""
    cmd = [sys.executable, "-m", "pipeline", "prepare", "--configs-dir", str(_configs(tmp_path))]
    cmd += [f"stages.crashy.runtime.main_pid={os.getpid()}", *overrides, "--workers", "1"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TOYS), str(REPO)]), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err), proc.pid


def _markers(cache: Path) -> list[Path]:
    """Every started marker (or temporary of one) anywhere under the cache, hidden folders included."""
    return sorted(Path(d) / f for d, _, files in os.walk(cache) for f in files if f.endswith(STARTED_SUFFIX))


def _stage_root(tmp_path: Path) -> Path:
    return tmp_path / "cache" / "alpha" / "crashy"


def _partial(tmp_path: Path) -> Path:
    (part,) = _stage_root(tmp_path).glob("*.partial")
    return part


def _records(folder: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((folder / "units").glob("*.json"))}


def test_a_segfaulting_unit_ends_one_prepare_then_runs_isolated_and_the_others_finish(tmp_path):
    cache = tmp_path / "cache"
    # 1: u1 segfaults in the prepare process itself: the process dies, faulthandler shows where
    first, pid1 = _prepare_subprocess(tmp_path, "stages.crashy.runtime.segv_units=[u1]")
    assert first.returncode == -signal.SIGSEGV, first.stderr
    assert "Segmentation fault" in first.stderr
    assert "in _segfault" in first.stderr and "in run_crashy" in first.stderr
    (marker,) = _markers(cache)
    assert marker.name == "u1.started" and marker.parent.name.endswith(".units")
    assert json.loads(marker.read_text())["pid"] == pid1
    assert list(_records(_partial(tmp_path))) == ["u0"]  # u2, u3 never ran

    # 2: the same command runs u2, u3 here, then u1 alone in a worker, whose death fails only u1
    second, pid2 = _prepare_subprocess(tmp_path, "stages.crashy.runtime.segv_units=[u1]")
    assert second.returncode == 1, second.stdout + second.stderr
    out = second.stdout
    assert f"unit u1 of stage crashy[alpha] was running when a prepare process died (pid {pid1}); {ISOLATED}" in out
    assert out.count(ISOLATED) == 1
    assert "FAILED crashy[alpha]: 3/4 units done" in out
    assert "unit u1: worker process died (killed by signal SIGSEGV while running this unit alone)" in out
    assert "to leave them out: add exclude: [u1] " in out
    assert "Segmentation fault" in second.stderr and "in _segfault" in second.stderr  # the worker's faulthandler
    part = _partial(tmp_path)
    recs = _records(part)
    assert sorted(recs) == ["u0", "u2", "u3"] and recs["u0"]["info"]["pid"] == pid1
    for u in ("u2", "u3"):  # in the prepare process, each with its own marker while it ran
        assert recs[u]["info"]["pid"] == pid2 and recs[u]["info"]["marker_pid"] == pid2
    assert "SIGSEGV" in json.loads((part / "failed" / "u1.json").read_text())["error"]
    (marker,) = _markers(cache)  # the isolated run died too: u1 stays isolated next time
    assert marker.name == "u1.started"
    worker_pid = json.loads(marker.read_text())["pid"]
    assert worker_pid not in (pid1, pid2)

    # 3: the crash gone, the resume runs only u1 (in a worker again) and promotes the stage
    third, pid3 = _prepare_subprocess(tmp_path)
    assert third.returncode == 0, third.stdout + third.stderr
    assert f"unit u1 of stage crashy[alpha] was running when a prepare process died (pid {worker_pid})" in third.stdout
    assert "FAILED" not in third.stdout
    final = _stage_root(tmp_path) / part.name.removesuffix(".partial")
    assert (final / "manifest.json").is_file() and not part.exists()
    done = _records(final)
    assert {u: done[u] for u in ("u0", "u2", "u3")} == {u: recs[u] for u in ("u0", "u2", "u3")}  # not rerun
    assert done["u1"]["info"]["pid"] not in (pid3, worker_pid)
    assert done["u1"]["info"]["marker_pid"] == done["u1"]["info"]["pid"]  # the isolated worker marked it
    assert (final / "u1" / "value.txt").read_text() == str(10 + 11)
    assert _markers(cache) == []


def test_gc_of_a_key_removes_its_started_markers(tmp_path):
    cache = tmp_path / "cache"
    first, _ = _prepare_subprocess(tmp_path, "stages.crashy.runtime.segv_units=[u1]")
    assert first.returncode == -signal.SIGSEGV, first.stderr
    part = _partial(tmp_path)
    key16 = part.name.removesuffix(".partial")
    (marker,) = _markers(cache)
    # a raw file changes: the recorded invocation now plans a new key; once that key is finished (it reused what it
    # could), the crashed one is unreachable
    (tmp_path / "raw" / "u0" / "f0.txt").write_text("7")
    assert prepare(_cfg(tmp_path), RunOptions(workers=1)).ok
    garbage = find_garbage(_configs(tmp_path))
    assert garbage.folders == [part]
    done = delete(garbage)
    assert done.folders == [part] and done.in_use == []
    assert not part.exists() and not marker.exists() and _markers(cache) == []
    assert not (cache / ".locks" / "alpha" / "crashy" / f"{key16}.units").exists()


def test_a_unit_that_raises_or_is_interrupted_in_process_leaves_no_marker(tmp_path):
    cache = tmp_path / "cache"
    res = prepare(_cfg(tmp_path, "stages.crashy.runtime.fail_units=[u1]"), RunOptions(workers=1))
    o = res.get("alpha", "crashy")
    assert o.state == FAILED and list(o.failed) == ["u1"]
    # it had its marker, naming this process, while it ran; the ones that finished had theirs too
    assert o.failed["u1"] == f"RuntimeError: crashy: failing on purpose (started marker pid {os.getpid()})"
    recs = _records(o.path)
    assert sorted(recs) == ["u0", "u2", "u3"]
    assert all(r["info"]["marker_pid"] == r["info"]["pid"] == os.getpid() for r in recs.values())
    assert _markers(cache) == []

    with pytest.raises(KeyboardInterrupt):
        prepare(_cfg(tmp_path, "stages.crashy.runtime.interrupt_units=[u1]"), RunOptions(workers=1))
    assert _markers(cache) == []


def test_a_marker_a_live_holder_left_is_no_suspect_and_one_of_a_dead_process_is(tmp_path, caplog):
    res = prepare(_cfg(tmp_path, "stages.crashy.runtime.fail_units=[u1,u2]"), RunOptions(workers=1))
    part = res.get("alpha", "crashy").path
    locks = UnitLocks(_stage_root(tmp_path).parent.parent / ".locks" / "alpha" / "crashy" / f"{part.stem}.lock")
    # u1: held by a live process (this one, as a concurrent prepare running it now) with its marker
    fd = try_claim(locks.unit("u1"))
    assert fd is not None
    mark_started(locks, "u1")
    # u2: marked by a process that died while running it (it never released anything: the kernel did)
    code = "import sys; from pathlib import Path; from pipeline.units import UnitLocks, try_claim, mark_started; "
    code += "l = UnitLocks(Path(sys.argv[1])); assert try_claim(l.unit('u2')) is not None; mark_started(l, 'u2')"
    child = subprocess.Popen([sys.executable, "-c", code, str(locks.stage)], cwd=REPO)
    assert child.wait(timeout=60) == 0
    try:
        with caplog.at_level(logging.INFO):
            res = prepare(_cfg(tmp_path), RunOptions(workers=1))
        o = res.get("alpha", "crashy")
        assert o.state == PENDING and o.busy == ["u1"] and o.ran == ["u2"]
        isolated = [r.getMessage() for r in caplog.records if ISOLATED in r.getMessage()]
        expected = f"unit u2 of stage crashy[alpha] was running when a prepare process died (pid {child.pid})"
        assert isolated == [f"{expected}; {ISOLATED}"]
        info = _records(part)["u2"]["info"]
        assert info["pid"] != os.getpid() and info["marker_pid"] == info["pid"]  # in a worker, which marked it
        assert [m.name for m in _markers(tmp_path / "cache")] == ["u1.started"]  # the live holder's, untouched
        assert json.loads(locks.started("u1").read_text())["pid"] == os.getpid()
    finally:
        release(fd)


def test_the_promotion_sweeps_the_marker_of_a_unit_whose_process_died_after_its_record(tmp_path):
    res = prepare(_cfg(tmp_path, "stages.crashy.runtime.fail_units=[u1]"), RunOptions(workers=1))
    part = res.get("alpha", "crashy").path
    locks = UnitLocks(tmp_path / "cache" / ".locks" / "alpha" / "crashy" / f"{part.stem}.lock")
    # u0 has its record; its process died between writing the record and removing the marker
    code = "import sys; from pathlib import Path; from pipeline.units import UnitLocks, mark_started; "
    code += "mark_started(UnitLocks(Path(sys.argv[1])), 'u0')"
    assert subprocess.run([sys.executable, "-c", code, str(locks.stage)], cwd=REPO, timeout=60).returncode == 0
    assert [m.name for m in _markers(tmp_path / "cache")] == ["u0.started"]
    res = prepare(_cfg(tmp_path), RunOptions(workers=1))
    o = res.get("alpha", "crashy")
    assert res.ok and o.ran == ["u1"] and (o.path / "manifest.json").is_file()
    assert _markers(tmp_path / "cache") == []


def test_a_started_marker_that_cannot_be_written_is_a_warning_and_the_units_still_run(tmp_path, monkeypatch, caplog):
    real_replace = os.replace

    def full_disk_for_markers(src, dst):  # a full disk (or a lock folder this user may not write) at the rename
        if str(dst).endswith(STARTED_SUFFIX):
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", full_disk_for_markers)
    with caplog.at_level(logging.WARNING):
        res = prepare(_cfg(tmp_path), RunOptions(workers=1))
    o = res.get("alpha", "crashy")
    assert res.ok and sorted(o.ran) == ["u0", "u1", "u2", "u3"] and (o.path / "manifest.json").is_file()
    assert all(r["info"]["marker_pid"] is None for r in _records(o.path).values())
    warned = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warned) == 4 and all("cannot write its started marker" in m and "No space" in m for m in warned)
    assert _markers(tmp_path / "cache") == []  # no temporary left behind either
