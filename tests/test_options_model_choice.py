"""What `load_network` builds and says about it: the error of a checkpoint whose recorded config does not fit its
weights names that config (it said model=full, which was never built), random weights name their model, and a
checkpoint given with random_init=true is refused (it was silently ignored)."""

import logging

import pytest
import torch

from endo3r.model.checkpoint import MODEL_CONFIG_KEY
from endo3r.model.config import load_model_config
from endo3r.model.endo3r import Endo3R
from endo3r.options import ReconstructorOptions, load_network


def test_a_recorded_config_that_does_not_fit_is_named_in_the_error(tmp_path):
    torch.manual_seed(0)
    lying = tmp_path / "lying.pth"
    wide = load_model_config("tiny", ["enc_embed_dim=96"]).to_dict()
    torch.save({"model": Endo3R(load_model_config("tiny")).state_dict(), MODEL_CONFIG_KEY: wide}, lying)
    with pytest.raises(ValueError, match=r"lying\.pth does not fit the model config it records: .*; pass model=tiny"):
        load_network(ReconstructorOptions(ckpt=str(lying)), "test")


def test_random_weights_name_the_model_built(caplog):
    with caplog.at_level(logging.WARNING, logger="endo3r.options"):
        loaded = load_network(ReconstructorOptions(random_init=True, model="tiny"), "test")
    assert loaded.model.cfg == load_model_config("tiny")
    assert "the tiny model has random weights" in caplog.text


def test_random_weights_with_model_unset_say_full_is_the_default(caplog, monkeypatch):
    import endo3r.options

    built = []

    class Shapes(torch.nn.Module):  # the full ViT-L takes seconds to build: only its config matters here
        def __init__(self, cfg):
            super().__init__()
            built.append(cfg)

    monkeypatch.setattr(endo3r.options, "Endo3R", Shapes)
    with caplog.at_level(logging.WARNING, logger="endo3r.options"):
        load_network(ReconstructorOptions(random_init=True), "test")
    assert built == [load_model_config("full")]
    assert "the full model (model= unset: the default" in caplog.text  # it said "the None model"


def test_a_checkpoint_with_random_init_is_refused(tmp_path):
    path = tmp_path / "w.pth"
    torch.save({"model": {}}, path)
    with pytest.raises(ValueError, match=r"test: ckpt=.*w\.pth and random_init=true: pass one"):
        load_network(ReconstructorOptions(ckpt=str(path), random_init=True), "test")
