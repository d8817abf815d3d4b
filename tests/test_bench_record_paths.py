"""Bench records name their weights relative to the repository: an absolute path names the clone that ran it
(memory_ablation.json recorded another clone's /work/p1/endo3r/assets/demo_tiny.pth)."""

import json
from pathlib import Path

from _bench_modules import BENCH, bench_module

REPO = BENCH.parent


def test_repo_relative_names_a_path_inside_the_repository_from_its_root(tmp_path, monkeypatch):
    _results = bench_module("_results")
    assert _results.repo_relative(REPO / "endo3r" / "assets" / "demo_tiny.pth") == "endo3r/assets/demo_tiny.pth"
    monkeypatch.chdir(REPO / "bench")
    assert _results.repo_relative("../runs/synthetic/demo160/weights.pth") == "runs/synthetic/demo160/weights.pth"
    assert _results.repo_relative(tmp_path / "w.pth") == str(tmp_path / "w.pth")  # outside: where it is


def test_no_committed_record_names_its_weights_by_an_absolute_path():
    for f in sorted((BENCH / "results").glob("*.json")):
        record = json.loads(f.read_text())
        for key in ("weights", "ckpt"):
            value = record.get(key)
            assert not (isinstance(value, str) and Path(value).is_absolute()), f"{f.name}: {key}={value}"
