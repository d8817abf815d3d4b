"""`check_resume_fits` takes the resumed checkpoint as `read_checkpoint` read it (its `net.` prefix removed, its
recorded model config): a network that fits resumes, one of another depth is refused naming the config keys that
differ; a Lightning file torch cannot read weights-only is refused by that read, naming it."""

from __future__ import annotations

import pytest
import torch

from endo3r.model.checkpoint import read_checkpoint
from endo3r.model.config import load_model_config
from endo3r.training.module import Endo3RLitModule
from endo3r.training.train import check_resume_fits, compose


class Opaque:
    """An object outside torch's weights-only allow-list."""


def _module(*overrides: str) -> tuple[Endo3RLitModule, dict]:
    cfg = load_model_config("tiny", list(overrides)).to_dict()
    return Endo3RLitModule(cfg, {}, {}), cfg


def _lightning_file(path, module: Endo3RLitModule, model_cfg: dict, **extra) -> None:
    # the layout Lightning writes: the LightningModule's state dict (`net.` keys) and its hyper-parameters
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": {"model_cfg": model_cfg}, **extra}, path)


def test_a_fitting_checkpoint_passes_and_another_depth_is_refused_naming_the_difference(tmp_path):
    saved, saved_cfg = _module()
    last = tmp_path / "last.ckpt"
    _lightning_file(last, saved, saved_cfg, global_step=2)
    same, same_cfg = _module("mem_dropout=0.3")  # no weights of its own: it fits
    resumed = read_checkpoint(last)
    check_resume_fits(resumed, same, compose(["model=tiny"]), same_cfg)
    deeper, deeper_cfg = _module("enc_depth=3")
    cfg = compose(["model=tiny", "model_overrides=[enc_depth=3]"])
    with pytest.raises(ValueError, match=r"cannot resume .*last\.ckpt with model=tiny") as err:
        check_resume_fits(resumed, deeper, cfg, deeper_cfg)
    message = str(err.value)
    assert "enc_depth: 2 -> 3 (checkpoint -> this launch)" in message
    assert "missing, 0 unexpected, 0 of another shape" in message and "'dust3r.enc_blocks.2." in message


def test_a_checkpoint_with_objects_outside_the_allow_list_is_refused_naming_it(tmp_path):
    module, model_cfg = _module()
    last = tmp_path / "last.ckpt"
    _lightning_file(last, module, model_cfg, extra=Opaque())
    with pytest.raises(ValueError, match=r"last\.ckpt: holds objects outside the weights-only allow-list"):
        read_checkpoint(last)
