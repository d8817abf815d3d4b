"""Moving the raw data elsewhere with its mtimes kept (`mv`, `cp -p`) keeps each unit's own raw hash, not only the
dataset key: `keys.unit_file_hash` hashes paths relative to the unit's own folder, so per-unit reuse still finds
every unit after the raw data moved."""

from __future__ import annotations

import shutil

import engine_toy

from pipeline.keys import raw_fingerprint


def test_moving_the_raw_data_keeps_each_units_own_raw_hash(tmp_path):
    raw = engine_toy.write_raw(tmp_path / "a" / "raw", n_units=2)
    before = raw_fingerprint(engine_toy.FolderSource(str(raw)), ["u0", "u1"])
    moved = tmp_path / "b" / "deeper" / "raw"
    moved.parent.mkdir(parents=True)
    shutil.copytree(raw, moved, copy_function=shutil.copy2)  # copy2 keeps mtimes, as cp -p does
    shutil.rmtree(raw)
    after = raw_fingerprint(engine_toy.FolderSource(str(moved)), ["u0", "u1"])
    assert after.key == before.key  # the dataset key keeps
    assert after.units == before.units  # and so does each unit's part of it
