"""L_Dflow on ray-cast scenes with exact flow: zero when consistent, tracks flow errors, ignores moving objects."""

import numpy as np
import pytest
import torch
from _loss_scene import PRINCIPAL_POINT, default_cameras, make_scene

from endo3r.losses import CameraFit, estimate_K, fit_T_cw, flow_loss

SUP = torch.ones(1, dtype=torch.bool)


@pytest.fixture(scope="module")
def static():
    return make_scene(default_cameras(3))


def test_camera_fit_recovers_pose(static):
    """The Gauss-Newton PnP of frame-0 points against their exact frame-1 pixels returns the true T_cw."""
    s = static
    K = estimate_K(s["pts"][:, 0], principal_point=PRINCIPAL_POINT)
    assert torch.allclose(K, s["K"], atol=1e-6)
    uv = torch.as_tensor(np.stack(np.meshgrid(np.arange(32.0), np.arange(24.0)), -1))[None] + s["flow"][:, 0].permute(
        0, 2, 3, 1
    )
    T = fit_T_cw(
        s["pts"][:, 0].reshape(1, -1, 3), uv.reshape(1, -1, 2), s["flow_valid"][:, 0].reshape(1, -1).double(), K
    )
    assert torch.allclose(T[0], torch.linalg.inv(s["T_wc"][0, 1]), atol=1e-6)


def test_static_scene_exact_flow_is_zero(static):
    s = static
    loss, d = flow_loss(s["pts"].float(), s["flow"].float(), s["flow_valid"], SUP, principal_point=PRINCIPAL_POINT)
    assert d["flow/n"] > 0.8 * 2 * 24 * 32
    # only the bilinear lookup of a curved (non-bilinear) pointmap remains
    assert loss.item() < 2e-3
    assert d["flow/rigid"] < 1e-4


@pytest.mark.parametrize("d_px", [0.5, 2.0])
def test_flow_offset_gives_its_size(static, d_px):
    """A constant +d px error in the pseudo-GT flow costs ~d px (L1 |du| + |dv|)."""
    s = static
    f = s["flow"].clone()
    f[:, :, 0] += d_px
    loss, _ = flow_loss(s["pts"].float(), f.float(), s["flow_valid"], SUP, principal_point=PRINCIPAL_POINT)
    assert loss.item() == pytest.approx(d_px, rel=0.05)


def test_moving_object_costs_nothing():
    """An object moving on its own (scene flow != 0) with exact flow and pointmaps is explained by S."""
    shifts = np.array([[0, 0, 0], [6.0, 3.0, 0], [12.0, 4.5, -3.0]])
    m = make_scene(default_cameras(3), shifts)
    loss, d = flow_loss(m["pts"].float(), m["flow"].float(), m["flow_valid"], SUP, principal_point=PRINCIPAL_POINT)
    assert d["flow/rigid"] > 0.3  # a rigid explanation alone would be far off
    assert loss.item() < 0.02


def test_wrong_geometry_costs(static):
    """Frame 1's pointmap pushed sideways off frame 1's rays on its right half is penalised by about f dx / z."""
    s = static
    pts = s["pts"].clone()
    pts[:, 1, :, 16:, 0] += 2.0  # 2 mm at ~100 mm depth with f = 30: ~0.6 px on roughly half of the targets
    loss, _ = flow_loss(pts.float(), s["flow"].float(), s["flow_valid"], SUP, principal_point=PRINCIPAL_POINT)
    assert 0.15 < loss.item() < 0.6


def test_gradients_finite_and_match_finite_differences():
    """Directional derivatives of the whole term (plain least-squares fit, so no detached robust weights) match
    central finite differences on a perturbed clip."""
    s = make_scene(default_cameras(2))
    torch.manual_seed(0)
    pts = (s["pts"] + 0.3 * torch.randn_like(s["pts"])).requires_grad_(True)

    def f(p):
        return flow_loss(
            p,
            s["flow"],
            s["flow_valid"],
            SUP,
            camera=CameraFit(iters=6, plain_iters=6),
            principal_point=PRINCIPAL_POINT,
        )[0]

    loss = f(pts)
    (grad,) = torch.autograd.grad(loss, pts)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    eps = 1e-7  # small enough that no pixel's L1 residual changes sign inside the step
    with torch.no_grad():
        for _ in range(3):
            v = torch.randn_like(pts)
            numeric = (f(pts + eps * v) - f(pts - eps * v)) / (2 * eps)
            assert numeric.item() == pytest.approx((grad * v).sum().item(), rel=1e-4, abs=1e-8)


def test_unsupervised_sample_gets_no_gradient(static):
    s = static
    pts = torch.cat([s["pts"], s["pts"]], 0).float()
    pts = (pts * torch.tensor([1.0, 1.02, 1.0])).requires_grad_(True)
    flow = torch.cat([s["flow"], s["flow"]], 0).float()
    fv = torch.cat([s["flow_valid"], s["flow_valid"]], 0)
    loss, _ = flow_loss(pts, flow, fv, torch.tensor([True, False]), principal_point=PRINCIPAL_POINT)
    loss.backward()
    assert pts.grad[1].abs().sum() == 0 and pts.grad[0].abs().sum() > 0


def test_empty_mask_is_exact_zero(static):
    s = static
    pts = s["pts"].float().requires_grad_(True)
    for sup, valid in [(torch.tensor([False]), s["flow_valid"]), (SUP, torch.zeros_like(s["flow_valid"]))]:
        loss, d = flow_loss(pts, s["flow"].float(), valid, sup, principal_point=PRINCIPAL_POINT)
        assert loss.item() == 0.0 and d["flow/n"] == 0
        loss.backward()
        assert torch.isfinite(pts.grad).all()


def test_bad_shape_is_a_clear_error(static):
    s = static
    with pytest.raises(ValueError, match="flow_fwd"):
        flow_loss(s["pts"], s["flow"].permute(0, 1, 3, 4, 2), s["flow_valid"], SUP, principal_point=PRINCIPAL_POINT)
