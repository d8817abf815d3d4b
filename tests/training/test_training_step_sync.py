"""A training step checks its loss and its predictions for non-finite values with one device synchronisation."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from _host_reads import HOST_READS, count_located_reads, plane_clip_batch
from torch import nn

from endo3r.model.config import load_model_config
from endo3r.training.module import Endo3RLitModule, finite_loss_and_clips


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


# ---- a whole training step: the real criterion, `_loss` and the logging path ------------------------------------
@pytest.fixture
def located_reads(monkeypatch) -> list[tuple[str, str]]:
    """(read, project file that made it) per host read; `nonzero` too: its output size waits for the device."""
    return count_located_reads(monkeypatch, (*HOST_READS, "nonzero"))


def test_a_whole_training_step_reads_the_host_once_outside_the_supervision_selection(located_reads):
    torch.manual_seed(0)
    module = Endo3RLitModule(load_model_config("tiny").to_dict(), {}, {})
    module._trainer = SimpleNamespace(world_size=1, global_step=0)
    logged = {}
    # Lightning's own self.log needs a running trainer; only our code is counted (its `_ResultMetric.update` keeps
    # tensors on the device; it reads them at the progress bar / logger cadence, which is Lightning's choice)
    module.log = lambda name, value, **kw: logged.__setitem__(name, value)
    batch = plane_clip_batch()
    located_reads.clear()
    loss = module.training_step(batch, 0)
    reads = sorted(located_reads)

    # our step: the one finiteness read of `_loss` and nothing from the details or the logging
    assert [r for r in reads if r[1].startswith("training/")] == [("tolist", "training/module.py")]
    # the criterion: one per active term to pick its supervised samples (nonzero: the selected batch's size is a
    # shape) and the calibration check naming uncalibrated clips; before the details were tensors, 15 reads in all
    assert [r for r in reads if r[1].startswith("losses/") and "camera_fit" not in r[1]] == [
        ("nonzero", "losses/terms.py")
    ] * 3 + [("tolist", "losses/criterion.py")]
    # the rest: the focal estimate's empty-pointmap warning check, one per `estimate_K` (L_Dflow, L_dep), made on a
    # CPU input only, where it costs no synchronisation (off the CPU it is skipped: test_geom_focal's meta-device
    # test). `estimate_K`'s own fallback is an unconditional torch.where, so camera_fit.py reads nothing.
    rest = [r for r in reads if not r[1].startswith(("training/", "losses/terms", "losses/criterion"))]
    assert rest == [("__bool__", "geometry/focal.py")] * 2

    # what was logged: every criterion detail, as a floating () tensor not yet read
    keys = {"flow", "flow/n", "flow/rigid", "flow/scene_flow", "depth", "depth/n", "depth/mse", "depth/grad"}
    keys |= {"conf", "conf/n", "conf/regr"}
    assert set(logged) == {"train/loss"} | {f"train/{k}" for k in keys}
    for name, value in logged.items():
        assert torch.is_tensor(value) and value.shape == () and value.is_floating_point(), name
        assert not value.requires_grad or name == "train/loss", name
    # every pixel of the plane is valid GT, in the T = 3 frames and the target branch's frame 1 (conf_both_branches)
    assert logged["train/conf/n"] == 2 * (3 + 1) * 32 * 48
    assert float(logged["train/loss"]) == float(loss)
