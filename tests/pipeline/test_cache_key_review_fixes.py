"""Review fixes of the cache keys: adapter options enter the raw fingerprint, and `gc` recomputes a recorded
prepare's keys under the environment and working directory that prepare had."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from hamlyn_toy import write_hamlyn_configs, write_hamlyn_root
from test_engine_run import Toy

from pipeline.cli import main
from pipeline.config import compose
from pipeline.gc import find_garbage
from pipeline.history import compose_invocation, read_history, record_invocation
from pipeline.keys import fingerprint_source
from pipeline.status import collect_status
from stages import make_source

TINY = ["stages.rectify.params.width=64", "stages.rectify.params.height=48", "progress=false"]


def _raw_key(adapter: str, root: Path, options: dict) -> str:
    source = make_source("d", {"adapter": adapter, "root": str(root), "options": options})
    return fingerprint_source(source, source.units())


@pytest.fixture(scope="module")
def hamlyn_root(tmp_path_factory) -> Path:
    """One tiny rectified Hamlyn sequence without extrinsics.txt, so `baseline_mm` decides the baseline."""
    return write_hamlyn_root(tmp_path_factory.mktemp("hamlyn"))


@pytest.fixture()
def hamlyn_configs(tmp_path) -> Path:
    """The project's configs plus a mix of Hamlyn alone."""
    return write_hamlyn_configs(tmp_path)


def test_an_adapter_option_changes_the_raw_key_and_its_default_written_out_does_not(hamlyn_root):
    base = _raw_key("hamlyn", hamlyn_root, {})
    assert _raw_key("hamlyn", hamlyn_root, {"baseline_mm": 4.0}) != base
    assert _raw_key("hamlyn", hamlyn_root, {"baseline_mm": 8.0}) != _raw_key("hamlyn", hamlyn_root, {"baseline_mm": 4})
    # defaults written explicitly (an int for a float field too) read the files the same way: the same key
    assert _raw_key("hamlyn", hamlyn_root, {"baseline_mm": None, "image_ext": ".jpg", "sequences": []}) == base
    assert _raw_key("hamlyn", hamlyn_root, {"baseline_mm": 4}) == _raw_key("hamlyn", hamlyn_root, {"baseline_mm": 4.0})


def test_fingerprint_info_holds_the_adapter_and_every_resolved_option(hamlyn_root):
    from endo3r.data.hamlyn import Options

    source = make_source("d", {"adapter": "hamlyn", "root": str(hamlyn_root), "options": {"baseline_mm": 5}})
    info = source.fingerprint_info()
    assert info["adapter"] == "hamlyn"
    assert set(info["options"]) == {f for f in Options.__dataclass_fields__}
    assert info["options"]["baseline_mm"] == 5.0 and info["options"]["depth_dir"] == Options().depth_dir
    with pytest.raises(ValueError, match="unknown option"):
        make_source("d", {"adapter": "hamlyn", "root": str(hamlyn_root), "options": {"baseline": 5}}).fingerprint_info()


@pytest.mark.parametrize(
    ("adapter", "options", "default"),
    [
        ("c3vd", {"depth_scale_mm": 0.01}, {"depth_scale_mm": 100.0 / 65535.0}),
        ("c3vd", {"depth_is_range": True}, {"depth_is_range": False}),
        ("c3vd", {"omni_centre_one_based": True}, {"omni_centre_one_based": False}),
        ("endomapper", {"scale_to_mm": 10.0}, {"scale_to_mm": 1}),
        ("stereomis", {"translation_scale_mm": 1.0}, {"translation_scale_mm": 1000}),
        ("stereomis", {"timestamp_scale_s": 1e-9}, {"timestamp_scale_s": 1.0}),
        ("endovis17", {"crop": None}, {"crop": [320, 28, 1280, 1024]}),
    ],
)
def test_the_options_the_review_named_enter_the_fingerprint_info(adapter, options, default, tmp_path):
    """No raw files needed: the info depends on the options alone (the files enter beside it)."""
    info = lambda opts: make_source(
        "d", {"adapter": adapter, "root": str(tmp_path), "options": opts}
    ).fingerprint_info()
    assert info(options) != info({})
    assert info(default) == info({})


def test_status_calls_the_stage_stale_after_an_option_change(hamlyn_root, hamlyn_configs, tmp_path, capsys):
    cache = tmp_path / "cache"
    common = ["mix=h", f"cache_root={cache}", f"datasets.hamlyn.source.root={hamlyn_root}", *TINY]
    args = ["--configs-dir", str(hamlyn_configs)]
    assert main(["prepare", *args, *common, "datasets.hamlyn.source.options.baseline_mm=4.0", "--only", "rectify"]) == 0
    capsys.readouterr()

    def rectify_row(*extra: str):
        (row,) = [r for r in collect_status(compose(hamlyn_configs, [*common, *extra])) if r.stage == "rectify"]
        return row

    assert rectify_row("datasets.hamlyn.source.options.baseline_mm=4.0").state == "cached"
    row = rectify_row("datasets.hamlyn.source.options.baseline_mm=8.0")
    assert row.state == "stale" and row.detail == "source option baseline_mm: 4.0 -> 8.0"
    # a second prepare with the new baseline runs instead of calling the old folder up to date
    assert main(["prepare", *args, *common, "datasets.hamlyn.source.options.baseline_mm=8.0", "--only", "rectify"]) == 0
    assert rectify_row("datasets.hamlyn.source.options.baseline_mm=8.0").state == "cached"
    assert len([p for p in (cache / "hamlyn" / "rectify").iterdir() if not p.name.startswith(".")]) == 2


def test_synthetic_generate_settings_render_and_stay_out_of_the_key(tmp_path):
    """`source.generate` says how missing files are made; the same rendered files give the same key with or
    without it, and changing it still renders / refuses as before."""
    root = tmp_path / "synthetic"
    gen = {"sequences": 1, "frames": 2, "width": 32, "height": 32}
    source = make_source("s", {"adapter": "synthetic_npz", "root": str(root), "generate": gen})
    source.materialize()
    assert sorted(p.name for p in root.glob("*.npz")) == ["sequence_0000.npz"]
    with_gen = fingerprint_source(source, source.units())
    plain = make_source("s", {"adapter": "synthetic_npz", "root": str(root)})
    assert fingerprint_source(plain, plain.units()) == with_gen
    assert plain.fingerprint_info() == {"adapter": "synthetic_npz", "options": {"glob": "*.npz", "sequences": []}}
    more = make_source("s", {"adapter": "synthetic_npz", "root": str(root), "generate": {**gen, "sequences": 2}})
    more.materialize()
    assert more.units() == ["sequence_0000", "sequence_0001"] and fingerprint_source(more, more.units()) != with_gen
    with pytest.raises(ValueError, match="rendered with"):
        make_source(
            "s", {"adapter": "synthetic_npz", "root": str(root), "generate": {**gen, "frames": 3}}
        ).materialize()


# ---- gc under another environment or working directory -------------------------------------------------------


def _copy_with_new_mtimes(src: Path, dst: Path) -> Path:
    """A plain copy (`cp -r`): same bytes, new mtimes, hence another raw fingerprint."""
    shutil.copytree(src, dst, copy_function=shutil.copyfile)
    for p in dst.rglob("*"):
        os.utime(p, ns=(p.stat().st_mtime_ns + 10**9, p.stat().st_mtime_ns + 10**9))
    return dst


def _key_folders(cache: Path) -> set[str]:
    return {
        f"{s.name}/{k.name}"
        for s in (cache / "alpha").iterdir()
        for k in s.iterdir()
        if s.is_dir() and not k.name.startswith(".")
    }


def _env_toy(tmp_path: Path) -> Toy:
    """The toy whose dataset root is `${ENDO3R_RAW}/alpha`, as the project's dataset yamls have it."""
    toy = Toy(tmp_path)
    (toy.cfg_dir / "datasets" / "alpha.yaml").write_text(
        "name: alpha\nsource:\n  root: ${oc.env:ENDO3R_RAW}/alpha\nstages: [count, double]\n"
    )
    return toy


def _prepared_under_raw_a(tmp_path, monkeypatch):
    """A toy whose raw root is ENDO3R_RAW=<tmp>/rawA, prepared once with the plain mix; returns (toy, rawA)."""
    toy = _env_toy(tmp_path)
    raw_a = tmp_path / "rawA"
    shutil.move(toy.raw, raw_a / "alpha")
    monkeypatch.setenv("ENDO3R_RAW", str(raw_a))
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir)]) == 0
    return toy, raw_a


def test_gc_under_another_endo3r_raw_deletes_nothing_the_recorded_prepare_needs(tmp_path, monkeypatch, capsys):
    toy, raw_a = _prepared_under_raw_a(tmp_path, monkeypatch)
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir), "stages.count.params.scale=2"]) == 0
    (toy.stage_root("count") / "0123456789abcdef").mkdir()  # an old key: gc must still find it
    live = _key_folders(toy.cache) - {"count/0123456789abcdef"}
    assert len(live) == 4

    _copy_with_new_mtimes(raw_a, tmp_path / "rawB")
    monkeypatch.setenv("ENDO3R_RAW", str(tmp_path / "rawB"))
    capsys.readouterr()
    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 0
    out = capsys.readouterr().out
    assert f"ENDO3R_RAW={raw_a}" in out and "deleted 1 folder(s)" in out
    assert _key_folders(toy.cache) == live
    assert os.environ["ENDO3R_RAW"] == str(tmp_path / "rawB")  # the recorded environment did not leak out

    monkeypatch.setenv("ENDO3R_RAW", str(raw_a))
    assert toy.states() == {"count": "cached", "double": "cached"}
    assert toy.states("stages.count.params.scale=2") == {"count": "cached", "double": "cached"}
    (inv, _) = read_history(toy.cache)
    assert dict(inv.env)["ENDO3R_RAW"] == str(raw_a) and inv.cwd == os.getcwd()


def test_gc_from_another_folder_keeps_what_a_relative_root_prepared(tmp_path, monkeypatch):
    toy = Toy(tmp_path)
    here, there = tmp_path / "here", tmp_path / "there"
    _copy_with_new_mtimes(toy.raw, here / "raw")  # toy.raw stays: the plain mix composition reads it
    _copy_with_new_mtimes(here / "raw", there / "raw")  # the same relative path names other files there
    monkeypatch.chdir(here)
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir), "datasets.alpha.source.root=raw"]) == 0
    before = _key_folders(toy.cache)
    assert len(before) == 2

    monkeypatch.chdir(there)
    assert find_garbage(toy.cfg_dir).folders == []
    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 0
    assert _key_folders(toy.cache) == before
    monkeypatch.chdir(here)
    assert toy.states("datasets.alpha.source.root=raw") == {"count": "cached", "double": "cached"}


def test_gc_keeps_a_dataset_whose_recorded_raw_root_is_gone_and_says_why(tmp_path, monkeypatch, capsys):
    toy, raw_a = _prepared_under_raw_a(tmp_path, monkeypatch)
    before = _key_folders(toy.cache)
    shutil.move(raw_a, tmp_path / "rawB")  # the prepare's raw data is elsewhere now: its keys cannot be computed
    monkeypatch.setenv("ENDO3R_RAW", str(tmp_path / "rawB"))
    os.utime(tmp_path / "rawB" / "alpha" / "u0" / "f0.txt", ns=(1, 1))  # and gc's own composition has other keys
    found = find_garbage(toy.cfg_dir)
    assert found.folders == []
    (why,) = found.skipped
    assert why.startswith("alpha (recorded invocation line 1: ") and str(raw_a) in why
    capsys.readouterr()
    assert main(["gc", "--configs-dir", str(toy.cfg_dir), "--yes"]) == 0
    assert "kept (keys unknown): alpha" in capsys.readouterr().out
    assert _key_folders(toy.cache) == before


def test_a_history_line_without_env_or_cwd_composes_as_before(tmp_path, monkeypatch):
    toy = _env_toy(tmp_path)
    raw_a = tmp_path / "rawA"
    shutil.move(toy.raw, raw_a / "alpha")
    monkeypatch.setenv("ENDO3R_RAW", str(raw_a))
    toy.run("stages.count.params.scale=2")
    toy.run()
    toy.cache.mkdir(exist_ok=True)
    (toy.cache / ".prepare_history.jsonl").write_text(
        '{"mix": "toy", "overrides": ["stages.count.params.scale=2"], "time": "2025-01-01T00:00:00Z"}\n'
    )
    (inv,) = read_history(toy.cache)
    assert inv.env is None and inv.cwd is None and inv.context() == ""
    assert find_garbage(toy.cfg_dir).folders == []  # under the same environment its keys are reached
    cfg, moved = compose_invocation(inv, toy.cfg_dir, toy.cache)
    assert not moved and cfg.datasets["alpha"].source["root"] == f"{raw_a}/alpha"


def test_the_same_overrides_under_another_environment_are_a_second_invocation(tmp_path, monkeypatch):
    toy = _env_toy(tmp_path)
    assert record_invocation(toy.cache, "toy", ["stages.count.params.scale=2"], env={"ENDO3R_RAW": "/a"})
    assert not record_invocation(toy.cache, "toy", ["stages.count.params.scale=2"], env={"ENDO3R_RAW": "/a"})
    assert record_invocation(toy.cache, "toy", ["stages.count.params.scale=2"], env={"ENDO3R_RAW": "/b"})
    assert record_invocation(toy.cache, "toy", ["stages.count.params.scale=2"], env={"ENDO3R_RAW": None})
    assert [dict(i.env) for i in read_history(toy.cache)] == [{"ENDO3R_RAW": v} for v in ("/a", "/b", None)]
    # replaying a recorded unset variable unsets it while composing, then puts the current value back
    monkeypatch.setenv("ENDO3R_RAW", str(tmp_path))
    inv = read_history(toy.cache)[2]
    with pytest.raises(ValueError, match="ENDO3R_RAW"):
        compose_invocation(inv, toy.cfg_dir, toy.cache)
    assert os.environ["ENDO3R_RAW"] == str(tmp_path)
    cfg, _ = compose_invocation(read_history(toy.cache)[1], toy.cfg_dir, toy.cache)
    assert cfg.datasets["alpha"].source["root"] == "/b/alpha"
