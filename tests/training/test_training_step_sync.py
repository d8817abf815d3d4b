"""A training step checks its loss and its predictions for non-finite values with one device synchronisation."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from torch import nn

from endo3r.model.config import load_model_config
from endo3r.training.module import Endo3RLitModule, finite_loss_and_clips

# Every way a tensor's value reaches the host (each one waits for the device to finish its queued work).
HOST_READS = ("__bool__", "item", "tolist", "numpy", "__float__", "__int__", "cpu")


@pytest.fixture
def host_reads(monkeypatch) -> list[str]:
    """The names of the host reads made while the test runs, in order."""
    reads = []
    for name in HOST_READS:
        real = getattr(torch.Tensor, name)

        def counted(self, *args, _real=real, _name=name, **kwargs):
            reads.append(_name)
            return _real(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, counted)
    return reads


def _pred(nan_clips: list[int], batch: int = 3) -> dict:
    pts = torch.ones(batch, 2, 4, 4, 3)
    conf = torch.ones(batch, 2, 4, 4)
    for b in nan_clips:
        conf[b, 1, 2, 3] = float("nan")
    return {"pts3d_world": pts, "conf": conf, "frame_ids": torch.arange(batch)}


def test_the_helper_reads_loss_and_clips_in_one_transfer(host_reads):
    assert finite_loss_and_clips(torch.tensor(2.0), _pred([])) == (True, [True, True, True])
    assert host_reads == ["tolist"]
    assert finite_loss_and_clips(torch.tensor(float("inf")), _pred([1])) == (False, [True, False, True])
    assert finite_loss_and_clips(torch.tensor(float("nan")), _pred([0, 2])) == (False, [False, True, False])
    assert host_reads == ["tolist"] * 3


class _FixedNet(nn.Module):
    """Returns a fixed prediction dict, so the step's own host reads are all that is counted."""

    def __init__(self, pred: dict):
        super().__init__()
        self.pred = pred

    def forward(self, rgb):
        return self.pred


def _module(pred: dict, loss: float) -> Endo3RLitModule:
    module = Endo3RLitModule(
        load_model_config("tiny").to_dict(), {}, {}, criterion=lambda pred, batch: (torch.tensor(loss), {})
    )
    module.net = _FixedNet(pred)
    module._trainer = SimpleNamespace(world_size=1, global_step=3)
    return module


def _batch(n: int = 3) -> dict:
    meta = [{"dataset": "d", "sequence": f"s{b}", "frames": [b, b + 1]} for b in range(n)]
    return {"rgb": torch.zeros(n, 2, 3, 8, 8), "meta": meta}


def test_a_finite_step_synchronises_once(host_reads):
    module = _module(_pred([]), 1.5)
    _, loss, _ = module._loss(_batch())
    assert host_reads == ["tolist"]
    assert float(loss) == 1.5


def test_the_messages_still_name_the_bad_clips():
    with pytest.raises(
        FloatingPointError, match=r"non-finite predictions .* global step 3 on clips \[\('d', 's1', 1\)\] of"
    ):
        _module(_pred([1]), 1.0)._loss(_batch())
    with pytest.raises(
        FloatingPointError, match=r"non-finite loss nan .* at global step 3 on clips \[\('d', 's0', 0\)"
    ):
        _module(_pred([]), float("nan"))._loss(_batch())
