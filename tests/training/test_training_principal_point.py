"""A training run estimates its cameras with its network's principal-point convention, and keeps that convention
when its init_ckpt was trained with another: the criterion fits, and the checkpoints record, the run's own."""

from __future__ import annotations

import pytest
import torch

from endo3r.geometry.camera import HALF_SIZE, PIXEL_CENTRE
from endo3r.model import Endo3R
from endo3r.model.config import load_model_config
from endo3r.training.module import Endo3RLitModule


def test_the_criterion_fits_cameras_with_the_networks_convention():
    for convention in (PIXEL_CENTRE, HALF_SIZE):
        cfg = {**load_model_config("tiny").to_dict(), "principal_point": convention}
        module = Endo3RLitModule(cfg, {}, {})
        assert module.criterion.principal_point == convention == module.net.cfg.principal_point


def test_a_public_layout_init_ckpt_does_not_change_the_runs_convention(tmp_path):
    torch.manual_seed(0)
    public = Endo3R(load_model_config("tiny"))
    torch.save({"model": public.state_dict()}, tmp_path / "spann3r_like.pth")  # no recorded config: half_size
    module = Endo3RLitModule(load_model_config("tiny").to_dict(), {}, {}, init_ckpt=str(tmp_path / "spann3r_like.pth"))
    module.load_init()
    assert all(torch.equal(v, public.state_dict()[k]) for k, v in module.net.state_dict().items())
    assert module.net.cfg.principal_point == PIXEL_CENTRE == module.criterion.principal_point
    assert module.hparams["model_cfg"]["principal_point"] == PIXEL_CENTRE


def test_loss_options_principal_point_is_refused_naming_the_model_key():
    from endo3r.training.module import LossConfig, build_criterion

    with pytest.raises(
        ValueError, match=r"loss\.options\.principal_point='half_size'.*model_overrides=\[principal_poi"
    ):
        build_criterion(LossConfig(options={"principal_point": "half_size"}), PIXEL_CENTRE)
