"""Two plain prepares of one key at once (per-unit locks), and pool workers that die with a SIGKILLed prepare."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import engine_toy
from test_engine_run import Toy

import pipeline.runner as runner
from pipeline.cli import main
from pipeline.keys import FileHashCache
from pipeline.plan import load_final, plan_dataset
from pipeline.store import MANIFEST_NAME, PARTIAL_SUFFIX, RESERVED_NAMES, TMP_PREFIX
from pipeline.units import BUSY, FOUND, GONE, RAN, UnitLocks, execute_unit, release, try_claim

REPO = Path(__file__).resolve().parents[2]


def _plan(toy: Toy, stage: str = "count"):
    cfg = toy.cfg()
    dplan = plan_dataset(cfg, cfg.datasets["alpha"], FileHashCache(toy.cache / "h.json", readonly=True))
    return dplan, dplan.stages[stage]


def _finals_problems(cache: Path) -> list[str]:
    """What is wrong with the finished folders under `cache`: files that do not match their manifest, entries the
    manifest does not name, temporaries anywhere under a final name."""
    problems = []
    for man in sorted(cache.rglob(MANIFEST_NAME)):
        folder = man.parent
        if folder.name.endswith(PARTIAL_SUFFIX):
            continue
        m = json.loads(man.read_text())
        ids = {u["id"] for u in m["units"]}
        for u in m["units"]:
            for f in u["files"]:
                p = folder / u["id"] / f["path"]
                if not p.is_file():
                    problems.append(f"missing {p}")
                elif hashlib.sha256(p.read_bytes()).hexdigest() != f["sha256"]:
                    problems.append(f"sha256 mismatch {p}")
        problems += [f"extra {e}" for e in folder.iterdir() if e.name not in ids | RESERVED_NAMES]
        problems += [f"temporary {p}" for p in folder.rglob("*") if p.name.startswith(TMP_PREFIX)]
    return problems


def _tree(root: Path) -> dict[str, bytes]:
    """relpath -> bytes of every file under root (run_info.json, which holds times, left out)."""
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "run_info.json"
    }


# ---------------------------------------------------------------- one process, a lock held by "another" one
# flock locks belong to an open file description, so a claim the test takes on its own descriptor excludes the
# engine in the same process exactly as another process's claim would.


def test_a_unit_held_elsewhere_is_skipped_left_pending_and_a_rerun_finishes_it(tmp_path, capsys):
    toy = Toy(tmp_path)
    _, plan = _plan(toy)
    fd = try_claim(UnitLocks(plan.dirs.lock).unit("u2"))
    assert fd is not None
    try:
        res = toy.run()
        count, double = res.get("alpha", "count"), res.get("alpha", "double")
        assert count.state == "pending" and count.busy == ["u2"] and count.done == 3 and count.failed == {}
        assert toy.called("count") == ["u0", "u1", "u3"]  # u2 was left to its holder
        assert double.state == "pending" and double.message == "input count pending on another prepare"
        assert res.ok  # exit 0, like a shard without --wait-shards
        assert not plan.dirs.final.exists() and not (plan.dirs.partial / "u2").exists()
        lines = runner.summary(res, "python -m pipeline prepare mix=toy")
        assert "count[alpha]: 3/4 done; 1 unit(s) held by another prepare (u2)" in lines
        assert lines[-1].startswith("another prepare of the same cache keys is running some units")
        assert lines[-1].endswith(": python -m pipeline prepare mix=toy")
        assert main(["prepare", "--configs-dir", str(toy.cfg_dir)]) == 0
        assert "held by another prepare (u2)" in capsys.readouterr().out
    finally:
        release(fd)
    toy.reset_calls()
    res = toy.run()
    assert res.ok and [o.state for o in res.outcomes] == ["done", "done"]
    assert toy.called("count") == ["u2"] and toy.called("double") == ["u0", "u1", "u2", "u3"]
    assert _finals_problems(toy.cache) == [] and toy.states() == {"count": "cached", "double": "cached"}


def test_finalise_does_not_promote_while_another_process_holds_a_unit(tmp_path, monkeypatch):
    toy = Toy(tmp_path)
    dplan, plan = _plan(toy)
    monkeypatch.setattr(runner, "_finalise", lambda *a, **k: False)
    toy.run(only=["count"])  # every unit recorded, nothing promoted
    monkeypatch.undo()
    fd = try_claim(UnitLocks(plan.dirs.lock).unit("u1"))  # e.g. a process that is redoing u1
    try:
        assert runner._finalise(plan, dplan.units, 0.0, runner.RunOptions()) is False
        assert plan.dirs.partial.is_dir() and not plan.dirs.final.exists()
        assert not (plan.dirs.partial / MANIFEST_NAME).exists()
    finally:
        release(fd)
    assert runner._finalise(plan, dplan.units, 0.0, runner.RunOptions()) is True
    assert sorted(load_final(plan)) == dplan.units and not plan.dirs.partial.exists()


def test_a_claimed_found_or_promoted_unit_is_not_touched(tmp_path):
    calls = []

    def run(ctx):
        calls.append(ctx.unit)
        (ctx.out_dir / "x.txt").write_text("new")

    locks = UnitLocks(tmp_path / ".locks" / "k.lock")
    task, partial = engine_toy.one_unit_task(tmp_path, run, locks=locks)

    # The partial folder was promoted (renamed away) by another process: nothing is recreated.
    res = execute_unit(task)
    assert (res.status, res.record, res.error) == (GONE, None, None) and not partial.exists() and calls == []

    # Another process is inside the unit: its half-written folder must survive (the reviewed bug wiped it).
    (partial / "u0").mkdir(parents=True)
    (partial / "u0" / "half.txt").write_text("half")
    fd = try_claim(locks.unit("u0"))
    try:
        res = execute_unit(task)
    finally:
        release(fd)
    assert res.status == BUSY and res.record is None and calls == []
    assert (partial / "u0" / "half.txt").read_text() == "half"

    # Free now: it runs, replacing the leftovers, and records its file.
    res = execute_unit(task)
    assert res.status == RAN and calls == ["u0"] and [f.path for f in res.record.files] == ["x.txt"]
    assert sorted(p.name for p in (partial / "u0").iterdir()) == ["x.txt"]

    # Recorded meanwhile (as when another process finished it after this one scanned): taken as it is.
    res = execute_unit(task)
    assert res.status == FOUND and calls == ["u0"] and res.record.files[0].sha256 == hashlib.sha256(b"new").hexdigest()

    # A record whose file is gone is not trusted: the unit runs again.
    (partial / "u0" / "x.txt").unlink()
    res = execute_unit(task)
    assert res.status == RAN and calls == ["u0", "u0"] and (partial / "u0" / "x.txt").read_text() == "new"


# ---------------------------------------------------------------- real processes


def _cli_setup(tmp_path: Path, n_units: int):
    mods = tmp_path / "mods"
    mods.mkdir()
    shutil.copy(Path(engine_toy.__file__), mods / "toyreg.py")
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=n_units)
    cfg = engine_toy.write_configs(tmp_path / "cfg", raw, tmp_path / "cache", registry="toyreg")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(mods), str(REPO)]), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "pipeline", "prepare", "--configs-dir", str(cfg)]
    return raw, cfg, env, cmd


def _calls(d: Path, stage: str) -> list[str]:
    return sorted(p.name.split("-")[1] for p in d.glob(f"{stage}-*")) if d.is_dir() else []


def _spawn(cmd, env, cwd, *overrides):
    return subprocess.Popen(
        [*cmd, *overrides], env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def test_two_plain_prepares_at_once_share_the_work_and_never_damage_a_finished_folder(tmp_path):
    raw, cfg, env, cmd = _cli_setup(tmp_path, n_units=6)
    units = [f"u{i}" for i in range(6)]
    ca, cb = tmp_path / "calls_a", tmp_path / "calls_b"
    slow = "stages.count.runtime.sleep=0.5"
    a = _spawn(
        cmd, env, tmp_path, slow, f"stages.count.runtime.calls_dir={ca}", f"stages.double.runtime.calls_dir={ca}"
    )
    # Start the second one while the first is inside `count` (one unit recorded, more to go).
    deadline = time.monotonic() + 30
    while not list((tmp_path / "cache" / "alpha" / "count").glob(f"*{PARTIAL_SUFFIX}/units/*.json")):
        assert a.poll() is None and time.monotonic() < deadline, a.stdout.read()
        time.sleep(0.02)
    b = _spawn(
        cmd, env, tmp_path, slow, f"stages.count.runtime.calls_dir={cb}", f"stages.double.runtime.calls_dir={cb}"
    )
    out_a, out_b = a.communicate(timeout=60)[0], b.communicate(timeout=60)[0]
    assert (a.returncode, b.returncode) == (0, 0), out_a + "\n----\n" + out_b

    # Every unit ran exactly once over both processes: neither redid (nor wiped) the other's units.
    for stage in ("count", "double"):
        assert sorted(_calls(ca, stage) + _calls(cb, stage)) == units, stage
    for out in (out_a, out_b):
        finished = "double[alpha] done: 6 units" in out or "double[alpha] up to date" in out
        assert finished or "held by another prepare" in out, out
    assert _finals_problems(tmp_path / "cache") == []
    assert not list((tmp_path / "cache").rglob(f"*{PARTIAL_SUFFIX}"))

    # Byte-identical to one uninterrupted run of its own.
    ref_cfg = engine_toy.write_configs(tmp_path / "cfg_ref", raw, tmp_path / "cache_ref", registry="toyreg")
    ref = subprocess.run([*cmd[:-1], str(ref_cfg)], env=env, cwd=tmp_path, capture_output=True, timeout=60)
    assert ref.returncode == 0, ref.stdout
    assert _tree(tmp_path / "cache" / "alpha") == _tree(tmp_path / "cache_ref" / "alpha")

    # A rerun is a no-op.
    cc = tmp_path / "calls_c"
    again = subprocess.run(
        [*cmd, f"stages.count.runtime.calls_dir={cc}", f"stages.double.runtime.calls_dir={cc}"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert again.returncode == 0 and not cc.exists(), again.stdout
    assert "count[alpha] up to date" in again.stdout and "double[alpha] up to date" in again.stdout


def _alive(pid: int) -> bool:
    """Whether `pid` is a running process (a zombie nobody has reaped yet counts as dead)."""
    stat = Path(f"/proc/{pid}/stat")
    if Path("/proc/self/stat").exists():
        try:
            return stat.read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
        except (FileNotFoundError, ProcessLookupError):
            return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_pool_workers_die_with_a_sigkilled_prepare(tmp_path):
    raw, cfg, env, cmd = _cli_setup(tmp_path, n_units=6)
    calls = tmp_path / "calls"
    p = _spawn(
        cmd, env, tmp_path, "workers=2", "stages.count.runtime.sleep=1.0", f"stages.count.runtime.calls_dir={calls}"
    )
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 30
        while len(workers) < 2:  # both workers are inside a unit (each notes its pid before sleeping)
            assert p.poll() is None and time.monotonic() < deadline, p.stdout.read()
            time.sleep(0.05)
            workers = {int(f.read_text()) for f in calls.glob("count-*") if f.read_text()} if calls.is_dir() else set()
        assert p.pid not in workers
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
        p.stdout.close()
        deadline = time.monotonic() + 5
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers), f"workers {sorted(workers)} outlived their SIGKILLed parent"
    finally:
        for w in workers:  # never leave a stray process behind, even when the test fails
            if _alive(w):
                os.kill(w, signal.SIGKILL)
    n_calls = len(list(calls.glob("count-*")))
    time.sleep(1.2)  # longer than one unit: a surviving worker would have started another one by now
    assert len(list(calls.glob("count-*"))) == n_calls

    rerun = subprocess.run([*cmd, "workers=2"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert "double[alpha] done: 6 units" in rerun.stdout
    assert _finals_problems(tmp_path / "cache") == []
