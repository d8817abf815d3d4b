"""A dataset that cannot be planned (a generated root rendered with other settings) fails once: one error naming
its stages as not run, both ways out (the matching overrides, or deleting the root), and no resume line."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

from _prepare_overrides import synthetic_overrides

from pipeline.cli import main
from pipeline.config import compose
from pipeline.runner import FAILED, RunOptions, prepare

REPO = Path(__file__).resolve().parents[2]
STAGES = ("rectify", "stereo_depth", "optical_flow", "video_depth", "pack")


def _rendered_root(tmp_path: Path, frames: int, width: int, height: int) -> Path:
    """A generated root whose record says it was rendered at these settings (no clip is needed to refuse it)."""
    raw = tmp_path / "raw" / "synthetic"
    raw.mkdir(parents=True)
    settings = {"frames": frames, "width": width, "height": height, "realism": {}}
    (raw / "generate.json").write_text(json.dumps(settings))
    return raw


def test_a_root_of_other_settings_fails_once_without_a_resume_line(tmp_path, capsys):
    raw = _rendered_root(tmp_path, 12, 80, 64)
    cache = tmp_path / "cache"
    argv = ["prepare", *synthetic_overrides(raw, cache, 4, 64, 48, "progress=false")]
    assert main(argv) == 1
    out = capsys.readouterr().out
    failed = [line for line in out.splitlines() if line.startswith("FAILED")]
    labels = ", ".join(f"{s}[synthetic]" for s in STAGES)
    assert len(failed) == 1, out
    assert failed[0].startswith(f"FAILED {labels}: not run, dataset synthetic cannot be planned: ValueError: {raw}: ")
    assert out.count("its sequences were rendered with") == 1  # the error once, not once per stage
    assert "to resume" not in out
    # both ways out: the overrides that match what was rendered, and deleting the root
    want = ["datasets.synthetic.source.generate.frames=12", "datasets.synthetic.source.generate.width=80"]
    assert " ".join(want + ["datasets.synthetic.source.generate.height=64"]) in out
    assert f"delete {raw}" in out
    assert not list(cache.glob("synthetic/*/*"))  # nothing was run


def test_the_overrides_the_error_names_do_plan(tmp_path):
    raw = _rendered_root(tmp_path, 5, 48, 32)
    base = synthetic_overrides(raw, tmp_path / "cache", 4, 64, 48, "progress=false")
    res = prepare(compose(REPO / "configs", base), RunOptions(dry_run=True))
    assert {o.state for o in res.outcomes} == {FAILED} and all(o.unplanned for o in res.outcomes)
    message = res.outcomes[0].message
    named = message.split("match the rendered sequences: ")[1].split(", or delete")[0]
    assert shlex.split(named) == [
        "datasets.synthetic.source.generate.frames=5",
        "datasets.synthetic.source.generate.width=48",
        "datasets.synthetic.source.generate.height=32",
    ]
    fixed = prepare(compose(REPO / "configs", [*base, *shlex.split(named)]), RunOptions(dry_run=True))
    assert not any(o.unplanned for o in fixed.outcomes), [o.message for o in fixed.outcomes]
