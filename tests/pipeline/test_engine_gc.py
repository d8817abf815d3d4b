"""`python -m pipeline gc`: old keys are listed, deleted only with --yes; live keys and unknown datasets are kept."""

from __future__ import annotations

from test_engine_run import Toy

from pipeline.cli import main
from pipeline.gc import find_garbage


def test_gc_lists_then_deletes_only_unreachable_keys(tmp_path, capsys):
    toy = Toy(tmp_path)
    toy.run("stages.count.params.scale=2")  # an old run
    toy.run()  # the current configs (scale 1)
    assert toy.states() == {"count": "cached", "double": "cached"}
    before = sorted(p.name for p in (toy.cache / "alpha" / "count").iterdir())
    assert len(before) == 2  # two keys of `count` (and two of `double`, which reads it)

    found = find_garbage(toy.cfg_dir)
    assert sorted(p.parent.name for p in found.folders) == ["count", "double"] and not found.skipped
    assert main(["gc", "--config-dir", str(toy.cfg_dir)]) == 0
    assert "rerun with --yes" in capsys.readouterr().out
    assert sorted(p.name for p in (toy.cache / "alpha" / "count").iterdir()) == before  # listing deletes nothing

    assert main(["gc", "--config-dir", str(toy.cfg_dir), "--yes"]) == 0
    assert "deleted 2 folder(s)" in capsys.readouterr().out
    assert toy.states() == {"count": "cached", "double": "cached"}  # the live keys are untouched
    assert all(len(list((toy.cache / "alpha" / s).iterdir())) == 1 for s in ("count", "double"))


def test_gc_keeps_a_dataset_whose_keys_cannot_be_computed(tmp_path):
    toy = Toy(tmp_path)
    toy.run("stages.count.params.scale=2")
    toy.run()
    # A second mix names a dataset whose raw folder is gone: its keys are unknown, so gc must not touch it.
    (toy.cfg_dir / "datasets" / "beta.yaml").write_text(
        f"name: beta\nsource: {{root: {tmp_path / 'missing'}}}\nstages: [count]\n"
    )
    (toy.cfg_dir / "mixes" / "other.yaml").write_text("datasets:\n  - {name: beta, weight: 1.0}\n")
    (toy.cache / "beta" / "count" / "0123456789abcdef").mkdir(parents=True)
    found = find_garbage(toy.cfg_dir)
    assert [s.split(" ")[0] for s in found.skipped] == ["beta"]
    assert all("beta" not in str(p) for p in found.folders) and len(found.folders) == 2


def test_gc_collects_the_leftovers_of_a_deletion_killed_midway(tmp_path, monkeypatch):
    """`remove_tree` renames to `.trash-*` first; a kill before its rmtree leaves that folder, which only gc sees."""
    import shutil

    from pipeline import store

    toy = Toy(tmp_path)
    toy.run()
    root = toy.cache / "alpha" / "count"
    (key,) = [p for p in root.iterdir() if not p.name.startswith(".")]
    unit = next(p for p in key.iterdir() if p.is_dir() and p.name not in ("units", "failed"))
    victim = root / "0000000000000000"
    shutil.copytree(key, victim)
    monkeypatch.setattr(store.shutil, "rmtree", lambda *a, **k: None)  # the kill, after the rename
    store.remove_tree(victim)
    store.remove_tree(unit)  # a unit folder of a live key, removed for a rerun
    monkeypatch.undo()
    trash = sorted(p for p in [*root.iterdir(), *key.iterdir()] if p.name.startswith(store.TRASH_PREFIX))
    assert len(trash) == 2
    found = find_garbage(toy.cfg_dir)
    assert sorted(found.folders) == trash  # nothing live, and the hidden trash is no longer invisible
    assert main(["gc", "--config-dir", str(toy.cfg_dir), "--yes"]) == 0
    assert not any(p.exists() for p in trash) and key.is_dir()
