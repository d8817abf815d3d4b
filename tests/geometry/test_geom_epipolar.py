"""Sampson distance: zero on exact correspondences, analytic value for a shifted one, gradcheck."""

import math

import torch
from _geom_scene import rigid, to_t

from endo3r.geometry.camera import invert_T, project, transform_points
from endo3r.geometry.epipolar import fundamental_from_poses, sampson_distance

K = torch.tensor([[80.0, 0, 32.0], [0, 85.0, 24.0], [0, 0, 1]], dtype=torch.float64)


def _two_views(seed=0, n=50):
    g = torch.Generator().manual_seed(seed)
    pts_w = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([40.0, 30.0, 30.0])
    pts_w = pts_w + torch.tensor([-20.0, -15.0, 40.0])
    T_wc0 = to_t(rigid(0.05, [0, 0, 1], [1.0, 0.5, -2.0]))
    T_wc1 = to_t(rigid(0.12, [0.2, 1.0, 0.1], [6.0, -1.5, 1.0]))
    uv0 = project(transform_points(invert_T(T_wc0), pts_w), K)
    uv1 = project(transform_points(invert_T(T_wc1), pts_w), K)
    return uv0, uv1, T_wc0, T_wc1


def test_zero_for_exact_correspondences():
    uv0, uv1, T0, T1 = _two_views()
    d = sampson_distance(uv0, uv1, T0, T1, K)
    assert d.shape == (50,)
    assert d.abs().max() < 1e-9
    F = fundamental_from_poses(T0, T1, K)
    x0 = torch.cat([uv0, torch.ones(50, 1, dtype=torch.float64)], -1)
    x1 = torch.cat([uv1, torch.ones(50, 1, dtype=torch.float64)], -1)
    assert (torch.einsum("ni,ij,nj->n", x1, F, x0).abs() < 1e-9).all()


def test_hand_computed_value_for_translation_along_x():
    """T_c1c0 = pure x translation: epipolar lines are rows, so F x0 = (0, 1/f, .) and F^T x1 = (0, -1/f, .)
    with unit baseline, x1^T F x0 = (v1 - v0)/f and the Sampson distance is |v1 - v0| / sqrt(2) in pixels."""
    f = 100.0
    Kf = torch.tensor([[f, 0, 40.0], [0, f, 30.0], [0, 0, 1]], dtype=torch.float64)
    T0 = torch.eye(4, dtype=torch.float64)
    T1 = torch.eye(4, dtype=torch.float64)
    T1[0, 3] = 7.0  # camera 1 is 7 mm to the right
    X = torch.tensor([[3.0, -2.0, 50.0], [-5.0, 4.0, 80.0]], dtype=torch.float64)
    uv0 = project(X, Kf)
    uv1 = project(X - torch.tensor([7.0, 0, 0], dtype=torch.float64), Kf)
    assert sampson_distance(uv0, uv1, T0, T1, Kf).abs().max() < 1e-12
    delta = torch.tensor([[0.0, 1.5], [4.0, -2.5]], dtype=torch.float64)  # (du, dv): du is along the line
    d = sampson_distance(uv0, uv1 + delta, T0, T1, Kf)
    expected = delta[:, 1].abs() / math.sqrt(2.0)
    assert torch.allclose(d, expected, atol=1e-12)
    d2 = sampson_distance(uv0, uv1 + delta, T0, T1, Kf, squared=True)
    assert torch.allclose(d2, expected**2, atol=1e-12)


def test_batched_pixel_grid_and_no_baseline():
    uv0, uv1, T0, T1 = _two_views(n=12)
    Tb0, Tb1 = torch.stack([T0, T0]), torch.stack([T1, T0])  # second item: identical cameras, no baseline
    d = sampson_distance(
        uv0.reshape(1, 3, 4, 2).expand(2, 3, 4, 2), uv1.reshape(1, 3, 4, 2).expand(2, 3, 4, 2), Tb0, Tb1, K
    )
    assert d.shape == (2, 3, 4)
    assert d[0].abs().max() < 1e-9
    assert torch.isfinite(d).all() and (d[1] == 0).all()  # undefined epipolar geometry: nothing is rejected


def test_gradcheck():
    uv0, uv1, T0, T1 = _two_views(n=6)
    uv1 = uv1 + 0.7  # away from 0, where |.| is not differentiable
    inputs = (
        uv0.clone().requires_grad_(),
        uv1.clone().requires_grad_(),
        T0.clone().requires_grad_(),
        T1.clone().requires_grad_(),
        K.clone().requires_grad_(),
    )
    assert torch.autograd.gradcheck(lambda a, b, c, d, e: sampson_distance(a, b, c, d, e), inputs)
    assert torch.autograd.gradcheck(lambda a, b, c, d, e: sampson_distance(a, b, c, d, e, squared=True), inputs)
