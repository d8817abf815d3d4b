"""The Makefile's variables reach the commands they name (read from `make -n`, nothing runs)."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="no make on this machine")


def _dry_run(*args: str) -> str:
    return subprocess.run(["make", "-n", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout


def test_bench_out_sends_every_record_elsewhere(tmp_path):
    out = tmp_path / "records"
    shown = _dry_run("bench", "PY=python", f"BENCH_OUT={out}")
    names = re.search(r"for b in ([\w ]+); do", shown).group(1).split()
    assert len(names) >= 5 and f"--out {out}/$b.json" in shown
    default = _dry_run("bench", "PY=python")
    assert "--out" not in default  # the tracked records under bench/results/


def test_venv_python_picks_the_interpreter_the_venv_is_made_with(tmp_path):
    venv = tmp_path / "venv"
    shown = _dry_run("install", f"VENV={venv}", "VENV_PYTHON=python3.12")
    assert f"python3.12 -m venv {venv}" in shown
    assert f"python3 -m venv {venv}" in _dry_run("install", f"VENV={venv}")


def test_a_venv_of_another_python_version_is_refused_naming_it(tmp_path):
    # a first `make` with a python3 the project refuses leaves .venv behind; `make VENV_PYTHON=python3.11` reused it
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").write_text("#!/bin/sh\necho 3.99\n")
    (venv / "bin" / "python").chmod(0o755)
    done = subprocess.run(
        ["make", "install", f"VENV={venv}", f"VENV_PYTHON={sys.executable}"], cwd=ROOT, capture_output=True, text=True
    )
    assert done.returncode != 0
    want = f"{venv} runs Python 3.99, not VENV_PYTHON={sys.executable}'s {sys.version_info[0]}.{sys.version_info[1]}"
    assert want in done.stderr and f"rm -rf {venv}" in done.stderr


def test_venv_python_is_checked_with_an_up_to_date_stamp_and_must_exist(tmp_path):
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").write_text("#!/bin/sh\necho 3.99\n")
    (venv / "bin" / "python").chmod(0o755)
    stamp = venv / ".installed"
    stamp.write_text(
        subprocess.run(
            "cat pyproject.toml setup.py | cksum", shell=True, cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout
    )  # up to date: the rule used to be skipped
    run = ["make", "install", f"VENV={venv}"]
    done = subprocess.run([*run, f"VENV_PYTHON={sys.executable}"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode != 0 and "runs Python 3.99" in done.stderr
    done = subprocess.run([*run, "VENV_PYTHON=no-such-python9"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode != 0 and "VENV_PYTHON=no-such-python9: no such interpreter on PATH" in done.stderr
    assert subprocess.run(run, cwd=ROOT, capture_output=True, text=True).returncode == 0  # no VENV_PYTHON: not checked
