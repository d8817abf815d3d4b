"""`make demo` with other weights writes beside the shipped weights' result, not over it; its printed list is what
it wrote; the shipped checkpoint records its model config, so loading it guesses nothing."""

import json
import logging
from pathlib import Path

from endo3r.demo import DEFAULT_OUT, DemoConfig, demo_weights_path, main, resolve_out


def test_default_out_by_weights(tmp_path):
    assert resolve_out(DemoConfig()).out == DEFAULT_OUT
    assert resolve_out(DemoConfig(ckpt=str(demo_weights_path()))).out == DEFAULT_OUT  # the shipped file, named
    run = "runs/synthetic/mine/checkpoints/last.ckpt"
    assert resolve_out(DemoConfig(ckpt=run)).out == "outputs/demo_mine"
    assert resolve_out(DemoConfig(ckpt="/w/other.pth")).out == "outputs/demo_other"
    assert resolve_out(DemoConfig(random_init=True)).out == "outputs/demo_random-init"
    assert resolve_out(DemoConfig(ckpt=run, out=str(tmp_path))).out == str(tmp_path)  # given: kept


def test_random_weights_write_beside_outputs_demo_and_list_what_they_wrote(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    main(["frames=3", "random_init=true"])
    printed = capsys.readouterr().out
    out = Path("outputs/demo_random-init")
    assert f"writing to {out}/" in printed
    assert out.is_dir() and not Path(DEFAULT_OUT).exists()
    (listing,) = [line for line in printed.splitlines() if line.startswith(f"demo outputs in {out}/: ")]
    names = listing.split(": ", 1)[1].split(", ")
    assert "meta.json" in names and "summary.json" in names
    assert all((out / name).exists() for name in names), names
    on_disk = {p.name + ("/" if p.is_dir() else "") for p in out.iterdir()}
    assert on_disk == set(names)  # nothing written goes unlisted
    assert json.loads((out / "meta.json").read_text())["frames"] == 3


def test_shipped_weights_record_the_tiny_config_and_load_without_guessing(caplog):
    import torch

    from endo3r.model.config import load_model_config
    from endo3r.options import ReconstructorOptions, load_network

    recorded = torch.load(demo_weights_path(), map_location="cpu", weights_only=True)["model_config"]
    assert recorded == load_model_config("tiny").to_dict()
    caplog.clear()
    with caplog.at_level(logging.INFO):
        loaded = load_network(ReconstructorOptions(ckpt=str(demo_weights_path())), "test")
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], [r.getMessage() for r in caplog.records]
    assert any("using the model config it records" in r.getMessage() for r in caplog.records)
    assert loaded.report.loaded and not loaded.report.missing and not loaded.report.mismatched
    assert tuple(loaded.model.cfg.img_size) == (64, 80)
