"""A stage whose config planning refuses (its weights file is not there yet) blocks only itself and the stages
reading it: `--only` runs the others meanwhile, `status` shows them as they are, and a full prepare says which
`--only` would run."""

from __future__ import annotations

import shutil

import engine_toy

from pipeline.config import compose
from pipeline.keys import FileHashCache
from pipeline.plan import unplannable
from pipeline.runner import RunOptions, prepare
from pipeline.status import collect_status, dataset_notes


def _setup(tmp_path):
    raw = engine_toy.write_raw(tmp_path / "raw")
    stages = ("count", "double", "weighted")
    cfg_dir = engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache", stages=stages)
    weights = tmp_path / "weights.txt"  # not there yet: a download under way
    return cfg_dir, weights, [f"stages.weighted.params.weights={weights}"]


def test_only_the_stages_not_reading_a_missing_weights_file_run_meanwhile(tmp_path):
    cfg_dir, weights, over = _setup(tmp_path)
    cfg = compose(cfg_dir, over)
    hashes = FileHashCache(cfg.cache_root / "h.json", readonly=True)
    blocked = unplannable(cfg, cfg.datasets["alpha"], hashes)
    assert list(blocked) == ["weighted"] and blocked["weighted"][0] == "weighted"
    assert isinstance(blocked["weighted"][1], FileNotFoundError) and "weights.txt" in str(blocked["weighted"][1])

    full = prepare(cfg)
    assert not full.ok and {o.state for o in full.outcomes} == {"failed"}
    (hint,) = {o.message for o in full.outcomes}
    assert hint.endswith("(the stages that do not read weighted can run meanwhile: --only count,double)")

    res = prepare(cfg, RunOptions(only=["count", "double"]))
    assert res.ok and [(o.stage, o.state) for o in res.outcomes] == [("count", "done"), ("double", "done")]

    rows = collect_status(cfg)
    cells = [(r.stage, r.cell) for r in rows]
    assert cells == [("count", "cached"), ("double", "cached"), ("weighted", "error (see note)")]
    (note,) = dataset_notes(rows)
    assert note.startswith("dataset alpha: weighted cannot be planned: FileNotFoundError: stage 'weighted': file ")

    weights.write_text("3\n")  # the download finished: the full prepare now runs what is left, nothing else
    res = prepare(cfg)
    assert res.ok and [(o.stage, o.state) for o in res.outcomes] == [
        ("count", "cached"),
        ("double", "cached"),
        ("weighted", "done"),
    ]


def test_without_raw_data_every_stage_is_missing_raw_data_first(tmp_path):
    # the raw folder is the first thing to fix: the weights error does not hide it
    cfg_dir, _, over = _setup(tmp_path)
    shutil.rmtree(tmp_path / "raw")
    assert {r.cell for r in collect_status(compose(cfg_dir, over))} == {"missing (no raw data)"}
