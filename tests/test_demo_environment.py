"""The demo's summary.json says what produced its numbers (as every bench record does): a summary copied into
bench/results/ (demo160_demo_summary.json) must carry the code revision and software beside the scores."""

import json
import platform

from endo3r.demo import main
from endo3r.provenance import provenance


def test_demo_summary_records_its_environment(tmp_path):
    main(["frames=3", f"out={tmp_path}", "random_init=true"])
    env = json.loads((tmp_path / "summary.json").read_text())["environment"]
    assert env["python"] == platform.python_version()
    assert env["commit"] == provenance()["commit"]  # this checkout's revision, not a constant
    assert "torch" in env  # the demo ran torch, so its version is part of what produced the numbers
