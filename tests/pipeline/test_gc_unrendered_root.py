"""`gc` and a generated dataset whose raw root a composition names but nothing has rendered: that composition reaches
no key of it (every key holds the raw fingerprint), so an orphaned key beside a recorded prepare's is listed; a root
that is partly rendered keeps its folders (the next prepare reuses the rendered units' outputs).

The audit's case: `EXP=debug`'s prepare renders its own `synthetic_debug` root, while `mix=synthetic` itself names
`<ENDO3R_RAW>/synthetic`, never rendered there."""

from __future__ import annotations

import shutil
from pathlib import Path

from pipeline.cli import main
from pipeline.gc import find_garbage
from pipeline.history import history_path

REPO_CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _tiny_configs(tmp_path: Path) -> Path:
    """A copy of the real configs whose synthetic dataset is tiny (2 sequences x 2 frames at 80x64, rectified at
    that size), so that every mix composes unchanged (gc's own overrides apply to all of them)."""
    configs = tmp_path / "configs"
    shutil.copytree(REPO_CONFIGS, configs)
    yaml = configs / "datasets" / "synthetic.yaml"
    text = yaml.read_text()
    for old, new in (
        ("generate: {sequences: 2, frames: 48}", "generate: {sequences: 2, frames: 2, width: 80, height: 64}"),
        ("params:", "params:\n  rectify: {width: 80, height: 64}"),
    ):
        assert text.count(old) == 1, f"{yaml}: expected one {old!r}"
        text = text.replace(old, new)
    yaml.write_text(text)
    return configs


def _prepare(configs: Path, root: Path, *extra: str) -> None:
    argv = ["prepare", "--configs-dir", str(configs), "mix=synthetic", f"datasets.synthetic.source.root={root}"]
    assert main([*argv, "progress=false", *extra, "--only", "rectify"]) == 0


def _orphaned_key(tmp_path, monkeypatch) -> tuple[Path, Path, Path]:
    """(configs folder, cache root, the rectify folder of a prepare whose history line was deleted) beside a
    recorded prepare's, both of `raw/synthetic_debug`; `raw/synthetic` (what `mix=synthetic` names) does not exist."""
    cache, raw = tmp_path / "cache", tmp_path / "raw"
    monkeypatch.setenv("ENDO3R_CACHE", str(cache))
    monkeypatch.setenv("ENDO3R_RAW", str(raw))
    monkeypatch.chdir(tmp_path)
    configs = _tiny_configs(tmp_path)
    _prepare(configs, raw / "synthetic_debug")
    recorded = {p.name for p in (cache / "synthetic" / "rectify").iterdir()}
    _prepare(configs, raw / "synthetic_debug", "stages.rectify.params.alpha=0.5")
    (orphan,) = [p for p in (cache / "synthetic" / "rectify").iterdir() if p.name not in recorded]
    history = history_path(cache)
    lines = history.read_text().splitlines(keepends=True)
    assert len(lines) == 2
    history.write_text(lines[0])  # forget the second prepare
    assert not (raw / "synthetic").exists()
    return configs, cache, orphan


def test_gc_lists_an_orphaned_key_while_the_mix_names_an_unrendered_root(tmp_path, monkeypatch, capsys):
    configs, cache, orphan = _orphaned_key(tmp_path, monkeypatch)
    found = find_garbage(configs, ["mix=synthetic"])
    assert found.folders == [orphan]
    assert not any(s.startswith("synthetic ") for s in found.skipped), found.skipped
    (why,) = found.unmade
    assert why.startswith("synthetic (mix synthetic: ") and f"{tmp_path / 'raw' / 'synthetic'} does not exist" in why

    capsys.readouterr()
    assert main(["gc", "--configs-dir", str(configs), "mix=synthetic"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert f"unreachable {orphan}" in out
    assert any(line.startswith("no key of it reached (raw data not made yet") for line in out), out
    assert not any(line.startswith("kept (keys unknown): synthetic") for line in out), out
    assert any(line.startswith("1 folder(s)") for line in out), out


def test_gc_keeps_the_folders_of_a_partly_rendered_root(tmp_path, monkeypatch):
    """One of the two sequences rendered at the mix's root (same settings): the next prepare renders the other and
    reuses the outputs of the first from the older folders, so an older key beside the recorded one stays."""
    raw = tmp_path / "raw"
    monkeypatch.setenv("ENDO3R_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ENDO3R_RAW", str(raw))
    configs = _tiny_configs(tmp_path)
    _prepare(configs, raw / "synthetic_debug")
    older = tmp_path / "cache" / "synthetic" / "rectify" / "0123456789abcdef"
    older.mkdir()
    assert find_garbage(configs).folders == [older]  # with raw/synthetic absent it is listed, as above

    (raw / "synthetic").mkdir()
    for name in ("generate.json", "sequence_0000.npz"):
        shutil.copy2(raw / "synthetic_debug" / name, raw / "synthetic" / name)
    found = find_garbage(configs)
    assert found.folders == [] and found.unmade == []
    (why,) = [s for s in found.skipped if s.startswith("synthetic ")]
    assert "RawNotReady" in why and "not fully rendered" in why and "reuses" in why
