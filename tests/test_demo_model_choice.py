"""The demo builds the model config a checkpoint records when model= is not given (its default `model: tiny`
overrode it: a file recording another config was refused as fitting no config in configs/model/), random weights
stay tiny, and a checkpoint given with random_init=true is refused rather than ignored."""

import pytest
import torch

from endo3r.demo import DemoConfig, demo_weights_path, main, resolve_weights
from endo3r.model.checkpoint import MODEL_CONFIG_KEY
from endo3r.model.config import load_model_config
from endo3r.model.endo3r import Endo3R
from endo3r.options import load_network, parse_options


def _demo_options(*argv: str) -> DemoConfig:
    return resolve_weights(parse_options(DemoConfig, list(argv), "endo3r.demo"))


def test_a_checkpoint_recording_a_config_of_no_yaml_loads_with_it(tmp_path):
    wide = load_model_config("tiny", ["enc_embed_dim=96"])
    torch.manual_seed(0)
    path = tmp_path / "wide_recorded.pth"
    torch.save({"model": Endo3R(wide).state_dict(), MODEL_CONFIG_KEY: wide.to_dict()}, path)
    loaded = load_network(_demo_options(f"ckpt={path}"), "endo3r.demo")
    assert loaded.model.cfg == wide
    assert not loaded.report.missing and not loaded.report.mismatched


def test_random_weights_are_tiny_unless_model_is_given():
    assert _demo_options("random_init=true").model == "tiny"
    assert _demo_options("random_init=true", "model=tiny160").model == "tiny160"


def test_a_checkpoint_with_random_init_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "demo"
    with pytest.raises(ValueError, match=r"ckpt=.*demo_tiny\.pth and random_init=true: pass one"):
        main([f"out={out}", "frames=3", "random_init=true", f"ckpt={demo_weights_path()}"])
    assert not out.exists()
