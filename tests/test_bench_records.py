"""Every benchmark says what produced its numbers: each bench/ script writes its record through bench/_results.py
(which adds an `environment` entry: code revision, interpreter, torch, cores, load, GPU), and every committed record
under bench/results/ has that entry (bench/gpu.sh's step log from the same helper, a demo summary copied here from
`endo3r.demo`, which records it too), because a CPU time means something only next to the machine, load and code
that produced it."""

import json
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def test_every_bench_script_writes_through_the_shared_helper():
    scripts = [p for p in sorted(BENCH.glob("*.py")) if not p.name.startswith("_")]
    assert len(scripts) > 10
    bare = [p.name for p in scripts if "write_result(" not in (src := p.read_text()) and "environment()" not in src]
    assert bare == []


def test_every_committed_record_has_its_environment():
    records = sorted((BENCH / "results").glob("*.json"))
    assert len(records) > 10
    missing = [p.name for p in records if "commit" not in json.loads(p.read_text()).get("environment", {})]
    assert missing == []
