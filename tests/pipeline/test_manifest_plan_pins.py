"""Manifests are bytewise deterministic (unit files and units sorted, totals counting files and bytes), a final
folder whose manifest names another full key is not taken as finished, and a source listing a unit twice is
refused at plan time: each keeps a stage from trusting or writing outputs that do not match its key."""

from __future__ import annotations

import json

import engine_toy
import pytest
from test_engine_run import Toy

from pipeline.keys import FileHashCache
from pipeline.manifest import FileEntry, UnitRecord, build_manifest, collect_unit_files
from pipeline.plan import load_final, plan_dataset


def test_unit_files_are_listed_sorted_by_path_whatever_the_directory_order(tmp_path):
    names = [f"f{i:02d}.bin" for i in range(30)][::-1] + ["sub/z.bin", "sub/a.bin", "a/b/c.bin"]
    for n in names:
        (tmp_path / n).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / n).write_bytes(n.encode())
    entries = collect_unit_files(tmp_path, fsync=False)
    assert [e.path for e in entries] == sorted(names)  # the manifest is bytewise deterministic only if sorted


def _rec(uid: str, sizes: list[int]) -> UnitRecord:
    return UnitRecord(id=uid, files=tuple(FileEntry(f"f{i}", n, "0" * 64) for i, n in enumerate(sizes)))


def test_manifest_units_are_sorted_and_totals_count_bytes():
    recs = [_rec("u2", [5]), _rec("u0", [100, 20]), _rec("u1", [])]
    m = build_manifest("s", 1, "k" * 64, "d", {}, {}, {}, recs)
    assert [u["id"] for u in m["units"]] == ["u0", "u1", "u2"]
    assert m["totals"] == {"units": 3, "files": 3, "bytes": 125}
    assert json.dumps(m) == json.dumps(build_manifest("s", 1, "k" * 64, "d", {}, {}, {}, recs[::-1]))


def test_a_final_folder_whose_manifest_holds_another_key_is_not_finished(tmp_path):
    toy = Toy(tmp_path, n_units=2)
    assert toy.run().ok
    cfg = toy.cfg()
    plan = plan_dataset(cfg, cfg.datasets["alpha"], FileHashCache(tmp_path / "h", readonly=True)).stages["count"]
    assert load_final(plan) is not None
    path = plan.dirs.final / "manifest.json"
    m = json.loads(path.read_text())
    m["key"] = plan.key[:16] + "0" * 48  # same folder name (16 hex digits), another full key
    path.write_text(json.dumps(m))
    assert load_final(plan) is None


def test_a_source_listing_a_unit_twice_is_refused(tmp_path, monkeypatch):
    toy = Toy(tmp_path, n_units=2)
    monkeypatch.setattr(engine_toy.FolderSource, "units", lambda self: ["u0", "u1", "u0"])
    cfg = toy.cfg()
    with pytest.raises(ValueError, match="lists a unit twice"):
        plan_dataset(cfg, cfg.datasets["alpha"], FileHashCache(tmp_path / "h", readonly=True))
