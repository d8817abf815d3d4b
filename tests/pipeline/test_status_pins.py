"""What `status` counts and offers: 'partial k/n' counts only the records of the dataset's own units (a partial
folder may keep records of units excluded or removed since), and only the mix's last recorded prepare is offered
as `status --last`. Either mistake makes status read done for work still to run, or point at another composition
than the one its note names."""

from __future__ import annotations

import engine_toy

from pipeline import runner
from pipeline.config import compose
from pipeline.history import record_invocation
from pipeline.manifest import record_path
from pipeline.status import collect_status, format_notes, mark_recorded


def test_partial_counts_only_records_of_the_datasets_units(tmp_path):
    """A partial folder may hold records of units the dataset no longer has (a sequence excluded or removed since):
    'partial k/n' must count this dataset's units only, or it can read 4/4 while two units are still to run."""
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=4)
    cfg_dir = engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache", stages=("count",))
    cfg = compose(cfg_dir, [f"stages.count.runtime.calls_dir={tmp_path / 'calls'}"])
    runner.prepare(cfg, runner.RunOptions(shard=(0, 2)))  # 2 of 4 units
    (row,) = collect_status(cfg)
    assert row.cell == "partial 2/4"
    part = row.plan.dirs.partial
    for stray in ("gone1", "gone2"):
        record_path(part, stray).write_text(record_path(part, "u0").read_text())
    (row,) = collect_status(cfg)
    assert (row.state, row.done, row.total) == ("partial", 2, 4), row.cell


def test_only_the_last_recorded_invocation_is_offered_as_status_last(tmp_path):
    """`status --last` shows the mix's LAST recorded prepare; the note of a stage cached under an older one must
    not offer '(or: --last)', which would show another composition than the one the note names."""
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=2)
    cfg_dir = engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache", stages=("count",))
    calls = f"stages.count.runtime.calls_dir={tmp_path / 'calls'}"
    older = [calls, "stages.count.params.scale=2"]
    assert runner.prepare(compose(cfg_dir, older), runner.RunOptions()).ok
    cfg = compose(cfg_dir, [calls])
    record_invocation(cfg.cache_root, "toy", older, configs_dir=cfg_dir)
    record_invocation(cfg.cache_root, "toy", [calls, "stages.count.params.scale=3"], configs_dir=cfg_dir)  # never run
    rows = collect_status(cfg)
    assert mark_recorded(cfg, rows) == []
    (row,) = rows
    assert row.cached_under is not None and row.cached_under.invocation.line == 1
    notes = format_notes(rows, ["python", "-m", "pipeline", "status"])
    assert not any("--last" in n for n in notes), notes
