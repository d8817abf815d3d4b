"""An adapter option change (the source's `fingerprint_info`) gives the stage a new key and changes every unit's
digest too (keys.unit_digest: raw_info is dataset-wide), so per-unit reuse does not take all the units from the old
key and the option takes effect."""

from __future__ import annotations

import engine_toy
from test_engine_run import Toy

from pipeline.keys import FileHashCache
from pipeline.plan import plan_dataset


def _count_plan(toy, tmp_path, monkeypatch, opt):
    monkeypatch.setattr(engine_toy.FolderSource, "fingerprint_info", lambda self: {"opt": opt}, raising=False)
    cfg = toy.cfg()
    return plan_dataset(cfg, cfg.datasets["alpha"], FileHashCache(tmp_path / "h.json", readonly=True)).stages["count"]


def test_a_source_option_change_changes_every_units_digest(tmp_path, monkeypatch):
    toy = Toy(tmp_path, n_units=2)
    one, two = _count_plan(toy, tmp_path, monkeypatch, 1), _count_plan(toy, tmp_path, monkeypatch, 2)
    assert one.key != two.key
    for u in ("u0", "u1"):
        assert one.unit_digest(u, {}) != two.unit_digest(u, {}), u


def test_a_source_option_change_reruns_every_unit(tmp_path, monkeypatch):
    toy = Toy(tmp_path, n_units=2)
    monkeypatch.setattr(engine_toy.FolderSource, "fingerprint_info", lambda self: {"opt": 1}, raising=False)
    assert toy.run().ok
    monkeypatch.setattr(engine_toy.FolderSource, "fingerprint_info", lambda self: {"opt": 2}, raising=False)
    toy.reset_calls()
    res = toy.run()
    assert res.ok and toy.called("count") == ["u0", "u1"] and res.get("alpha", "count").reused == []
