"""`python -m pipeline`: SIGKILL in the middle then resume (byte-identical to an uninterrupted run), exit codes,
the resume hint, shards from SLURM variables."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import engine_toy
import pytest

from pipeline.cli import main, resume_command, shard_from_env

REPO = Path(__file__).resolve().parents[2]


def _tree(root: Path) -> dict[str, bytes]:
    """relpath -> bytes of every file under root, run_info.json (times, host) left out."""
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "run_info.json"
    }


def test_sigkill_then_resume_is_byte_identical_to_an_uninterrupted_run(tmp_path):
    mods = tmp_path / "mods"
    mods.mkdir()
    shutil.copy(Path(engine_toy.__file__), mods / "toyreg.py")
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=6)
    cfg_a = engine_toy.write_configs(tmp_path / "cfg_a", raw, tmp_path / "cache_a", registry="toyreg")
    cfg_b = engine_toy.write_configs(tmp_path / "cfg_b", raw, tmp_path / "cache_b", registry="toyreg")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(mods), str(REPO)])}
    cmd = [sys.executable, "-m", "pipeline", "prepare"]
    calls1, calls2 = tmp_path / "calls1", tmp_path / "calls2"

    proc = subprocess.Popen(
        [
            *cmd,
            "--configs-dir",
            str(cfg_a),
            "stages.count.runtime.sleep=0.3",
            f"stages.count.runtime.calls_dir={calls1}",
        ],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    count_root = tmp_path / "cache_a" / "alpha" / "count"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        recs = list(count_root.glob("*.partial/units/*.json"))
        if len(recs) >= 2:
            break
        assert proc.poll() is None, proc.stdout.read().decode()
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    (partial,) = count_root.glob("*.partial")
    finished = sorted(p.stem for p in (partial / "units").glob("*.json"))
    assert 2 <= len(finished) < 6 and not [p for p in count_root.iterdir() if p.suffix != ".partial"]

    resumed = subprocess.run(
        [*cmd, "--configs-dir", str(cfg_a), f"stages.count.runtime.calls_dir={calls2}"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "count[alpha] done: 6 units" in resumed.stdout and f"outputs: {tmp_path / 'cache_a'}" in resumed.stdout
    rerun = sorted(p.name.split("-")[1] for p in calls2.glob("count-*"))
    assert rerun == sorted({f"u{i}" for i in range(6)} - set(finished))  # finished units were not redone

    fresh = subprocess.run([*cmd, "--configs-dir", str(cfg_b)], env=env, cwd=tmp_path, capture_output=True, timeout=60)
    assert fresh.returncode == 0, fresh.stdout
    a, b = _tree(tmp_path / "cache_a" / "alpha"), _tree(tmp_path / "cache_b" / "alpha")
    assert sorted(a) == sorted(b) and any(k.endswith("/manifest.json") for k in a)
    assert a == b


def test_cli_failure_prints_what_failed_and_how_to_resume(tmp_path, capsys, caplog):
    raw = engine_toy.write_raw(tmp_path / "raw")
    cfg = engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache")
    argv = ["prepare", "--configs-dir", str(cfg), "stages.count.runtime.fail_units=[u1]", "--force"]
    assert main(argv) == 1
    out = capsys.readouterr().out
    assert "FAILED count[alpha]: 3/4 units done" in out and "unit u1: RuntimeError: injected failure in unit u1" in out
    assert "SKIPPED double[alpha]: input count not finished" in out
    assert f"outputs: {tmp_path / 'cache'}" in out
    hint = next(ln for ln in out.splitlines() if ln.startswith("to resume"))
    assert hint.endswith(f"-m pipeline prepare --configs-dir {cfg} 'stages.count.runtime.fail_units=[u1]'")

    assert main(["status", "--configs-dir", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "partial 3/4 (failed: u1)" in out and "missing" in out and f"cache: {tmp_path / 'cache'}" in out

    caplog.set_level("INFO")
    assert main(["prepare", "--configs-dir", str(cfg), "--dry-run"]) == 0
    assert "dry run: nothing was written" in capsys.readouterr().out
    assert "count[alpha] would run 1 unit(s) (3/4 done)" in caplog.text
    assert main(["prepare", "--configs-dir", str(cfg), "wrkers=1"]) == 2
    assert "unknown key 'wrkers'" in capsys.readouterr().err
    assert main(["prepare", "--configs-dir", str(cfg), "--shard", "0/2"]) == 0
    assert main(["prepare", "--configs-dir", str(cfg), "--shard", "2/2"]) == 2


def test_resume_command_drops_force_and_from():
    cmd = resume_command(["prepare", "mix=x", "--force", "--from", "flow", "--only=a,b", "--from=pack"])
    assert cmd.endswith("-m pipeline prepare mix=x --only=a,b")
    # a dry run that fails (a dataset cannot be planned) must not hint a command that again writes nothing
    cmd = resume_command(["prepare", "--dry-run", "datasets.a.source.root=/my data"])
    assert cmd.endswith("-m pipeline prepare 'datasets.a.source.root=/my data'")


def test_shard_from_slurm_variables():
    assert shard_from_env({}) is None
    env = {"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "4", "SLURM_ARRAY_TASK_MIN": "1"}
    assert shard_from_env(env) == (2, 4)
    assert shard_from_env({"SLURM_ARRAY_TASK_ID": "0", "SLURM_ARRAY_TASK_COUNT": "2"}) == (0, 2)
    with pytest.raises(ValueError, match="SLURM"):
        shard_from_env({"SLURM_ARRAY_TASK_ID": "0"})


def test_datasets_flag_restricts_prepare_and_status_to_some_datasets(tmp_path, capsys):
    raw = engine_toy.write_raw(tmp_path / "raw")
    cfg = engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache")
    (cfg / "datasets" / "beta.yaml").write_text(f"name: beta\nsource: {{root: {raw}}}\nstages: [count]\n")
    (cfg / "mixes" / "toy.yaml").write_text("datasets:\n  - {name: alpha}\n  - {name: beta}\n")
    assert main(["prepare", "--configs-dir", str(cfg), "--datasets", "beta"]) == 0
    assert (tmp_path / "cache" / "beta").is_dir() and not (tmp_path / "cache" / "alpha").exists()
    capsys.readouterr()
    assert main(["status", "--configs-dir", str(cfg)]) == 0
    rows = {ln.split()[0]: ln.split()[1:] for ln in capsys.readouterr().out.splitlines()[2:4]}
    assert rows == {"alpha": ["missing", "missing"], "beta": ["cached", "-"]}
    assert main(["status", "--configs-dir", str(cfg), "--datasets", "alpha"]) == 0
    assert "beta" not in capsys.readouterr().out
    assert main(["prepare", "--configs-dir", str(cfg), "--datasets", "gamma"]) == 2
    assert "['gamma'] not in mix 'toy'; its datasets: ['alpha', 'beta']" in capsys.readouterr().err


def test_shard_from_a_stepped_slurm_array_covers_every_shard_once():
    # sbatch --array=1-7:2 runs tasks 1, 3, 5, 7: they must be shards 0..3 of 4, not 0, 2 and two errors.
    base = {"SLURM_ARRAY_TASK_COUNT": "4", "SLURM_ARRAY_TASK_MIN": "1", "SLURM_ARRAY_TASK_MAX": "7"}
    step = {**base, "SLURM_ARRAY_TASK_STEP": "2"}
    assert [shard_from_env({**step, "SLURM_ARRAY_TASK_ID": str(t)}) for t in (1, 3, 5, 7)] == [
        (0, 4),
        (1, 4),
        (2, 4),
        (3, 4),
    ]
    # IDs 1,3,5,7 reported with step 1 (a list, not a range): not mappable onto I/N, refused by name
    with pytest.raises(ValueError, match="SLURM_ARRAY_TASK_MAX.*evenly stepped.*--shard I/N"):
        shard_from_env({**base, "SLURM_ARRAY_TASK_ID": "3"})
