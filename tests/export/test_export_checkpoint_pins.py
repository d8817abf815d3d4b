"""`export_weights` writes fp32 weights whatever precision the training run kept them in: the released endo3r.pth
layout is fp32, and a 16-mixed or bf16 run's checkpoint exported as is would have other consumers of the file load
half-precision parameters."""

from __future__ import annotations

import torch

from endo3r.export.checkpoint import export_weights
from endo3r.model.config import load_model_config
from endo3r.model.endo3r import Endo3R


def test_exported_weights_are_fp32_whatever_the_training_precision(tmp_path):
    cfg = load_model_config("tiny").to_dict()
    torch.manual_seed(0)
    own = Endo3R(load_model_config("tiny")).state_dict()
    sd = {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in own.items()}
    src = tmp_path / "half.pth"
    torch.save({"model": sd, "model_config": cfg}, src)
    out = export_weights(src, tmp_path / "out.pth")
    model = torch.load(out, weights_only=True)["model"]
    dtypes = {v.dtype for v in model.values() if v.is_floating_point()}
    assert dtypes == {torch.float32}, dtypes
