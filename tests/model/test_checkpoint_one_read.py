"""A command's start-up reads its checkpoint once: the recorded config, the shapes it fits, the weights and the
`metric` record (meta.json `units`) all come from one `torch.load`, with `ckpt_trust` applied to it.

Random-weight tiny models saved as an export writes them (`{'model', 'model_config', 'metric'}`) and as the released
files are (`{'model'}` alone).
"""

import json

import pytest
import torch

from endo3r.export.writer import UNITS_MM, UNITS_MODEL
from endo3r.model.checkpoint import METRIC_KEY, MODEL_CONFIG_KEY, read_checkpoint
from endo3r.model.config import load_model_config
from endo3r.model.endo3r import Endo3R
from endo3r.options import ReconstructorOptions, load_network
from endo3r.reconstruct import main as reconstruct_main
from tests.export._gt_folder import noise_frames


class Opaque:
    """An object outside torch's weights-only allow-list: its file loads only with ckpt_trust=true."""


def _state() -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    return Endo3R(load_model_config("tiny")).state_dict()


@pytest.fixture
def count_loads(monkeypatch):
    """The list of every `torch.load` call's path from here on."""
    calls = []
    real = torch.load

    def counting(f, *args, **kwargs):
        calls.append(str(f))
        return real(f, *args, **kwargs)

    monkeypatch.setattr(torch, "load", counting)
    return calls


def _reconstruct(tmp_path, ckpt, *extra: str) -> str:
    frames = noise_frames(tmp_path / "frames", 2, seed=1)
    out = tmp_path / "out"
    reconstruct_main([f"input={frames}", f"out={out}", f"ckpt={ckpt}", "policy=spann3r", "flow=null",
                      "preview=false", "images=false", *extra])  # fmt: skip
    return json.loads((out / "meta.json").read_text())["units"]


def test_reconstruct_reads_a_config_less_checkpoint_once(tmp_path, count_loads):
    # no recorded config: the loader matches its shapes to configs/model/ (tiny), then loads it
    ckpt = tmp_path / "released_layout.pth"
    torch.save({"model": _state()}, ckpt)
    count_loads.clear()
    assert _reconstruct(tmp_path, ckpt) == UNITS_MODEL
    assert count_loads == [str(ckpt)]  # before: 4 (config, shapes, weights, metric)


def test_reconstruct_reads_an_exported_metric_checkpoint_once(tmp_path, count_loads):
    ckpt = tmp_path / "exported.pth"
    torch.save({"model": _state(), MODEL_CONFIG_KEY: load_model_config("tiny160").to_dict(), METRIC_KEY: True}, ckpt)
    count_loads.clear()
    assert _reconstruct(tmp_path, ckpt) == UNITS_MM
    assert count_loads == [str(ckpt)]


def test_a_trusted_only_metric_checkpoint_reports_mm_with_ckpt_trust(tmp_path, count_loads):
    ckpt = tmp_path / "trusted_only.pth"
    payload = {"model": _state(), MODEL_CONFIG_KEY: load_model_config("tiny").to_dict(), METRIC_KEY: True}
    torch.save({**payload, "extra": Opaque()}, ckpt)
    with pytest.raises(ValueError, match="ckpt_trust=true"):
        load_network(ReconstructorOptions(ckpt=str(ckpt)), "test")
    loaded = load_network(ReconstructorOptions(ckpt=str(ckpt), ckpt_trust=True), "test")
    assert loaded.metric is True and loaded.model.cfg == load_model_config("tiny")
    assert loaded.report.missing == []
    count_loads.clear()
    assert _reconstruct(tmp_path, ckpt, "ckpt_trust=true") == UNITS_MM  # before: model units (the file "not metric")
    # one file read: the weights-only attempt torch refuses, then the trusted unpickle
    assert count_loads == [str(ckpt), str(ckpt)]


def test_random_weights_and_a_released_file_are_not_metric(tmp_path):
    assert load_network(ReconstructorOptions(random_init=True, model="tiny"), "test").metric is False
    ckpt = tmp_path / "plain.pth"
    torch.save(_state(), ckpt)  # a bare state dict records nothing
    got = read_checkpoint(ckpt)
    assert got.metric is None and got.model_config is None and set(got.state_dict) == set(_state())
    assert load_network(ReconstructorOptions(ckpt=str(ckpt)), "test").metric is False


def test_endo3r_checkpoint_exports_a_trusted_only_training_file_with_its_metric_flag(tmp_path, count_loads, capsys):
    from endo3r.export.checkpoint import main as export_main

    cfg = load_model_config("tiny").to_dict()
    hparams = {"model_cfg": cfg, "loss_cfg": {"options": {"metric_scale": True}, "weights": {"conf": 1.0}}}
    last = tmp_path / "last.ckpt"
    torch.save({"state_dict": {"net." + k: v for k, v in _state().items()}, "hyper_parameters": hparams,
                "callbacks": Opaque()}, last)  # fmt: skip
    assert export_main([str(last), str(tmp_path / "no.pth")]) == 2
    assert "ckpt_trust=true" in capsys.readouterr().err
    count_loads.clear()
    assert export_main([str(last), str(tmp_path / "mine.pth"), "--trust"]) == 0
    assert count_loads == [str(last), str(last)]  # one read of the source (refused weights-only, then trusted)
    out = torch.load(tmp_path / "mine.pth", map_location="cpu", weights_only=True)
    assert out[METRIC_KEY] is True and out[MODEL_CONFIG_KEY] == cfg
    assert set(out["model"]) == set(_state())
