"""The criterion's details are detached () tensors on the loss's device, read by nobody inside the loss: each
Python float made there would be one host synchronisation per number and training step."""

import numpy as np
import pytest
import torch
from _host_reads import count_located_reads
from _loss_scene import PRINCIPAL_POINT, H, W, default_cameras, make_scene
from test_losses_criterion import _batch, _pred, terms_by_hand

from endo3r.geometry.camera import PIXEL_CENTRE
from endo3r.losses import Criterion, depth_loss, flow_loss


@pytest.fixture(scope="module")
def scene():
    return make_scene(default_cameras(3), np.array([[0, 0, 0], [6.0, 3.0, 0], [12.0, 4.5, -3.0]]))


@pytest.fixture
def reads(monkeypatch) -> list[tuple[str, str]]:
    """(read, file of endo3r/ that made it, or 'elsewhere') per host read."""
    return count_located_reads(monkeypatch)


def test_details_are_detached_scalar_tensors_equal_to_the_terms(scene, reads):
    pred = _pred(scene, 2)
    sup = {"conf": [True, True], "flow": [True, False], "depth": [False, True], "metric": [False, False]}
    batch = _batch(scene, 2, sup)
    reads.clear()
    loss, d = Criterion({"flow": 0.3, "depth": 2.0, "conf": 0.5}, principal_point=PIXEL_CENTRE)(pred, batch)
    # no detail was read; what the loss files read is the calibration check (B flags, to name uncalibrated clips)
    # (the focal estimate's NaN fallbacks in geometry/focal.py and losses/camera_fit.py are no details)
    assert [r for r in reads if r[1] in ("losses/criterion.py", "losses/terms.py")] == [
        ("tolist", "losses/criterion.py")
    ]
    for k, v in d.items():
        assert torch.is_tensor(v) and v.shape == () and not v.requires_grad and v.device == loss.device, k
        # pixel counts exact as int64; the values floating (L_dep's mse / grad in the float64 of its fit)
        assert v.dtype == torch.int64 if k.endswith("/n") else v.is_floating_point(), k
    assert torch.equal(d["loss"], loss.detach())

    (lc, dc), (lf, df), (ld, dd), _ = terms_by_hand(pred, batch, sup)
    assert float(d["conf"]) == pytest.approx(float(lc), rel=1e-6)
    assert float(d["flow"]) == pytest.approx(float(lf), rel=1e-6)
    assert float(d["depth"]) == pytest.approx(float(ld), rel=1e-6)
    assert float(d["loss"]) == pytest.approx(0.3 * float(lf) + 2.0 * float(ld) + 0.5 * float(lc), rel=1e-6)
    # the pixel counts are exact integers: depth supervises sample 1 only, every pixel of its T frames
    assert int(d["depth/n"]) == 3 * H * W
    assert {k for k in {**dc, **df, **dd}} == set(d) - {"loss"}


def test_an_unsupervised_term_reads_nothing_and_details_zeros(scene, reads):
    pred = _pred(scene, 2)
    off = [False, False]
    reads.clear()
    for fn, args in (
        (flow_loss, (scene["flow"].float().expand(2, -1, -1, -1, -1), scene["flow_valid"].expand(2, -1, -1, -1))),
        (depth_loss, (scene["depth"].float().expand(2, -1, -1, -1), torch.ones(2, 3, H, W, dtype=torch.bool))),
    ):
        loss, d = fn(pred["pts3d_world"], *args, torch.tensor(off), principal_point=PRINCIPAL_POINT)
        assert all(torch.is_tensor(v) and v.shape == () for v in d.values())
        assert all(torch.equal(v, torch.zeros((), dtype=v.dtype)) for v in d.values())
    assert reads == []
