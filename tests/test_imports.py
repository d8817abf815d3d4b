"""Every command-line entry and every module the stage registry pulls in imports on its own, in a fresh
interpreter: an import cycle only shows when the module that closes it is imported first, which the test suite's
own import order hides (a cycle between the C3VD adapter and the omnidirectional camera once broke `make
prepare-data` while every in-process test passed)."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENTRIES = [
    "pipeline.cli",
    "stages",
    "endo3r.data",
    "endo3r.data.synthetic",
    "endo3r.reconstruct",
    "endo3r.frames",
    "endo3r.options",
    "endo3r.provenance",
    "endo3r.cli",
    "endo3r.export.view",
    "endo3r.export.writer",
    "endo3r.demo",
    "endo3r.demo_train",
    "endo3r.training.train",
    "endo3r.evaluation.evaluate",
    "endo3r.export.checkpoint",
    "endo3r.export.plot",
]
# every backend: the stages import them before endo3r.data, and user scripts may import any of them first
ENTRIES += sorted(f"endo3r.backends.{p.stem}" for p in (REPO / "endo3r" / "backends").glob("[a-z]*.py"))


def test_each_entry_imports_alone_in_a_fresh_interpreter():
    procs = {
        m: subprocess.Popen(
            [sys.executable, "-c", f"import {m}"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for m in ENTRIES
    }
    failed = {}
    for m, p in procs.items():
        _, err = p.communicate(timeout=120)
        if p.returncode != 0:
            failed[m] = err.strip().splitlines()[-1] if err.strip() else f"exit {p.returncode}"
    assert not failed, failed
