"""L_dep: estimated-camera depth, affine invariance in inverse depth, MiDaS gradient matching on ramps."""

import numpy as np
import pytest
import torch
from _loss_scene import PRINCIPAL_POINT, default_cameras, make_scene

from endo3r.losses import depth_loss, gradient_matching, predicted_depth

SUP = torch.ones(1, dtype=torch.bool)


@pytest.fixture(scope="module")
def scene():
    return make_scene(default_cameras(3))


def test_predicted_depth_is_each_cameras_z(scene):
    """Estimated K (frame 0) and per-frame PnP of the exact global pointmaps give back the GT depth."""
    z = predicted_depth(scene["pts"], principal_point=PRINCIPAL_POINT)
    assert torch.allclose(z, scene["depth"], rtol=1e-8)


def test_affine_inverse_depth_label_is_zero(scene):
    s = scene
    label = 0.37 / s["depth"] + 0.05  # affine in inverse depth, arbitrary scale and shift
    valid = torch.ones_like(label, dtype=torch.bool)
    pts = (2.0 * s["pts"]).float().requires_grad_(True)  # the prediction's own scale must not matter
    loss, d = depth_loss(pts, label.float(), valid, SUP, principal_point=PRINCIPAL_POINT)
    assert d["depth/n"] == valid.numel()
    assert loss.item() < 1e-8
    loss.backward()
    assert torch.isfinite(pts.grad).all()


def test_non_affine_label_costs(scene):
    s = scene
    label = (1.0 / s["depth"]) ** 2 * 1e4  # a convex, not affine, function of inverse depth
    valid = torch.ones_like(label, dtype=torch.bool)
    loss, d = depth_loss(s["pts"].float(), label.float(), valid, SUP, principal_point=PRINCIPAL_POINT)
    assert (
        d["depth/mse"] > 0
        and d["depth/grad"] > 0
        and loss.item() == pytest.approx(float(d["depth/mse"] + d["depth/grad"]))
    )


def test_gradient_matching_horizontal_ramp():
    """R = a u on a full mask: scale k has differences a 2^k on Hk (Wk - 1) pairs, divided by Hk Wk pixels."""
    H, W, a = 16, 24, 0.3
    u = torch.arange(W, dtype=torch.float64).expand(2, H, W)
    mask = torch.ones(2, H, W, dtype=torch.bool)
    expected = 0.0
    for k in range(4):
        Hk, Wk = len(range(0, H, 2**k)), len(range(0, W, 2**k))
        expected += a * 2**k * 2 * Hk * (Wk - 1) / (2 * Hk * Wk)
    assert gradient_matching(a * u, mask, scales=4).item() == pytest.approx(expected, rel=1e-12)
    # a constant offset and the vertical direction of a horizontal ramp contribute nothing
    assert gradient_matching(a * u + 5.0, mask, scales=4).item() == pytest.approx(expected, rel=1e-12)


def test_gradient_matching_skips_pairs_with_an_invalid_pixel():
    """Vertical ramp R = a v, one masked row at scale 0: the two pairs touching it drop out per column."""
    H, W, a = 6, 5, 2.0
    v = torch.arange(H, dtype=torch.float64)[:, None].expand(1, H, W)
    mask = torch.ones(1, H, W, dtype=torch.bool)
    mask[0, 2] = False
    expected = a * W * (H - 1 - 2) / (W * (H - 1))
    assert gradient_matching(a * v, mask, scales=1).item() == pytest.approx(expected, rel=1e-12)
    assert gradient_matching(a * v, torch.zeros_like(mask), scales=4).item() == 0.0


def test_masking(scene):
    s = scene
    pts = torch.cat([s["pts"], 1.1 * s["pts"]]).float().requires_grad_(True)
    label = torch.rand(2, *s["depth"].shape[1:])
    valid = torch.ones_like(label, dtype=torch.bool)
    loss, d = depth_loss(pts, label, valid, torch.tensor([False, True]), principal_point=PRINCIPAL_POINT)
    loss.backward()
    assert d["depth/n"] == valid[1].numel() and (pts.grad[0] == 0).all() and pts.grad[1].abs().sum() > 0
    loss, d = depth_loss(
        pts, label, torch.zeros_like(valid), torch.tensor([True, True]), principal_point=PRINCIPAL_POINT
    )
    assert loss.item() == 0.0 and d["depth/n"] == 0


def test_label_units_do_not_matter_for_zero(scene):
    """Inverse depth in any unit (here 1/m) is still affine in the prediction's inverse depth."""
    s = scene
    label = torch.as_tensor(np.asarray(1000.0 / s["depth"].numpy()))
    loss, _ = depth_loss(
        s["pts"], label, torch.ones_like(label, dtype=torch.bool), SUP, principal_point=PRINCIPAL_POINT
    )
    assert loss.item() < 1e-12
