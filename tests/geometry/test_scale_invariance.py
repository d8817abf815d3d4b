"""The closed-form fits do not depend on the scene's or the prediction's length unit.

Before: `fit_scale_shift` called a prediction in small units singular (s = 0, no gradient) and, through the depth
protocols and L_dep, scored predictions in large units as constants; `fit_T_cw`'s damping floor froze the
translation once depths reached ~1e3 units, so L_dep and L_Dflow changed with the prediction's global scale.
"""

import numpy as np
import pytest
import torch
from _geom_scene import rigid

from endo3r.geometry.align import fit_scale_shift
from endo3r.geometry.camera import HALF_SIZE
from endo3r.geometry.pose_gn import fit_T_cw
from endo3r.losses.terms import depth_loss, flow_loss

H, W, F = 12, 16, 16.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
T_WC = np.stack([np.eye(4), rigid(0.02, [0.3, 1.0, 0.1], [1.5, -0.8, 2.0])])
"""Two cameras (frame 0 the world) one frame of endoscope motion apart, millimetres."""
UNITS = (1e-3, 1.0, 1e3, 1e5)


def _pixels() -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([u, v], -1)


def _surface(T_wc: np.ndarray) -> np.ndarray:
    """(H, W, 3) world points of the slanted plane n . X = 100 seen by camera T_wc (depth ~100 mm)."""
    uv = _pixels()
    d = np.concatenate([(uv - K[:2, 2]) / F, np.ones((H, W, 1))], -1) @ T_wc[:3, :3].T
    n = np.array([0.1, -0.05, 1.0])
    return T_wc[:3, 3] + ((100.0 - n @ T_wc[:3, 3]) / (d @ n))[..., None] * d


def _scene() -> dict:
    """Exact pointmaps (1, 2, H, W, 3), depths (1, 2, H, W), forward flow 0 -> 1 (1, 1, 2, H, W) and its validity."""
    pts = np.stack([_surface(T) for T in T_WC])
    depth = np.stack([((pts[t] - T_WC[t][:3, 3]) @ T_WC[t][:3, :3])[..., 2] for t in range(2)])
    T_cw1 = np.linalg.inv(T_WC[1])
    pc = pts[0] @ T_cw1[:3, :3].T + T_cw1[:3, 3]
    uv1 = pc[..., :2] / pc[..., 2:] * F + K[:2, 2]
    valid = (uv1[..., 0] >= 0) & (uv1[..., 0] <= W - 1) & (uv1[..., 1] >= 0) & (uv1[..., 1] <= H - 1)

    def t(x, dtype=torch.float64):
        return torch.as_tensor(np.asarray(x)[None], dtype=dtype)

    return {
        "pts": t(pts),
        "depth": t(depth),
        "flow": t((uv1 - _pixels()).transpose(2, 0, 1)[None]),
        "flow_valid": t(valid[None], torch.bool),
        "K": t(K),
    }


@pytest.mark.parametrize("k", [10.0**e for e in range(-9, 10)])
def test_fit_scale_shift_recovers_the_analytic_fit_at_any_prediction_unit(k):
    x = torch.tensor([1.0, 2.0, 3.0, 5.0], dtype=torch.float64)
    s, b = fit_scale_shift(k * x, 2.0 * x + 1.0)
    assert float(s) == pytest.approx(2.0 / k, rel=1e-12) and float(b) == pytest.approx(1.0, abs=1e-12)
    # a small spread on a large mean (inverse depths of a far, shallow scene): the raw normal equations cancel
    s, b = fit_scale_shift(k * (1e4 + x), 2.0 * x + 1.0)
    assert float(s) == pytest.approx(2.0 / k, rel=1e-8) and float(b) == pytest.approx(1.0 - 2e4, rel=1e-8)
    # a constant prediction stays singular in any unit, in float32 too: s = 0, b = the target's mean
    for dtype in (torch.float64, torch.float32):
        s0, b0 = fit_scale_shift(torch.full((4,), 0.1 * k, dtype=dtype), (2.0 * x + 1.0).to(dtype))
        assert float(s0) == 0.0 and float(b0) == pytest.approx(6.5, rel=1e-6)


def test_fit_scale_shift_weights_batches_and_gradients_in_small_units():
    g = torch.Generator().manual_seed(0)
    pred = torch.rand(3, 20, generator=g, dtype=torch.float64) + 0.5
    target = -1.5 * pred + 0.25 + 0.01 * torch.randn(3, 20, generator=g, dtype=torch.float64)
    w = (torch.rand(3, 20, generator=g) > 0.3).double()
    s1, b1 = fit_scale_shift(pred, target, w)
    s2, b2 = fit_scale_shift(1e-7 * pred, target, w)
    torch.testing.assert_close(s2 * 1e-7, s1, rtol=1e-10, atol=0)
    torch.testing.assert_close(b2, b1, rtol=1e-10, atol=1e-12)
    # no weight at all: s = 0, b = 0, never NaN
    s0, b0 = fit_scale_shift(pred, target, torch.zeros_like(w))
    assert (s0 == 0).all() and (b0 == 0).all()
    # the unit-scaled fit is differentiable (before, it sat on the s = 0 branch with a zero gradient)
    inputs = (pred[0].clone().requires_grad_(), target[0].clone().requires_grad_())
    assert torch.autograd.gradcheck(
        lambda p, t: torch.stack(fit_scale_shift(1e-7 * p, t)) * torch.tensor([1e-7, 1.0]), inputs
    )
    p = (1e-7 * pred[0]).requires_grad_()
    fit_scale_shift(p, target[0])[0].backward()
    assert p.grad.abs().max() > 0


def test_fit_T_cw_is_invariant_to_the_scene_unit():
    # exact correspondences of camera 1, the same scene in four units at once (one batch: per-sample units)
    X = torch.as_tensor(_surface(T_WC[1])).reshape(1, -1, 3)
    pts = torch.cat([X * k for k in UNITS])
    uv = torch.as_tensor(_pixels()).reshape(1, -1, 2).expand(len(UNITS), -1, -1)
    Kt = torch.as_tensor(K).expand(len(UNITS), 3, 3)
    T = fit_T_cw(pts, uv, torch.ones(len(UNITS), H * W, dtype=torch.float64), Kt)  # the default 12 steps
    T_true = np.linalg.inv(T_WC[1])
    for i, k in enumerate(UNITS):
        R_err = T[i, :3, :3].numpy() @ T_true[:3, :3].T
        angle = np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))
        assert angle < 1e-7, (k, angle)
        t_rel = np.linalg.norm(T[i, :3, 3].numpy() / k - T_true[:3, 3]) / np.linalg.norm(T_true[:3, 3])
        assert t_rel < 1e-6, (k, t_rel)


def test_fit_T_cw_gradient_scales_with_the_unit():
    # t is homogeneous of degree 1 in the points, so d t / d X does not change with the unit; R has degree 0
    X = torch.as_tensor(_surface(T_WC[1])).reshape(1, -1, 3)[:, ::3]
    uv = torch.as_tensor(_pixels()).reshape(1, -1, 2)[:, ::3]
    grads = []
    for k in (1.0, 1e4):
        P = (X * k).requires_grad_()
        T = fit_T_cw(P, uv, torch.ones(1, P.shape[1], dtype=torch.float64), torch.as_tensor(K)[None])
        (g,) = torch.autograd.grad(T[0, :3, 3].sum(), P)
        grads.append(g)
    assert grads[0].abs().max() > 0
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-5, atol=1e-9 * float(grads[0].abs().max()))


def _noisy_prediction(scene: dict) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    pts = scene["pts"].clone()
    pts[:, 1:] += 0.5 * torch.randn(pts[:, 1:].shape, generator=g, dtype=torch.float64)
    return pts


def test_depth_loss_does_not_depend_on_the_prediction_unit():
    torch.set_num_threads(1)
    scene = _scene()
    pts = _noisy_prediction(scene)
    g = torch.Generator().manual_seed(2)
    label = 1.0 / scene["depth"]
    label = label / label.median() + 0.05 * torch.randn(label.shape, generator=g, dtype=torch.float64)
    valid, sup = scene["depth"] > 0, torch.ones(1, dtype=torch.bool)
    losses = [float(depth_loss(pts * k, label, valid, sup, K=scene["K"], principal_point=HALF_SIZE)[0]) for k in UNITS]
    assert losses[1] > 1e-3  # an imperfect prediction: a real loss to compare
    np.testing.assert_allclose(losses, losses[1], rtol=1e-6)


def test_flow_loss_does_not_depend_on_the_prediction_unit():
    torch.set_num_threads(1)
    scene = _scene()
    pts, sup = _noisy_prediction(scene), torch.ones(1, dtype=torch.bool)
    for K_in in (scene["K"], None):  # calibrated, and K estimated from the pointmap
        losses = [
            float(flow_loss(pts * k, scene["flow"], scene["flow_valid"], sup, K=K_in, principal_point=HALF_SIZE)[0])
            for k in UNITS
        ]
        assert losses[1] > 1e-3
        np.testing.assert_allclose(losses, losses[1], rtol=1e-6)
