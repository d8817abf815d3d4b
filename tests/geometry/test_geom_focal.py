"""Weiszfeld focal estimation on synthetic pointmaps from a known K."""

import logging

import pytest
import torch

from endo3r.geometry.camera import HALF_SIZE, depth_to_pts3d_cam
from endo3r.geometry.focal import estimate_focal, focal_base
from endo3r.losses.camera_fit import estimate_K


def _pointmap(f, H=48, W=64, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float64)
    depth = 30 + 60 * torch.rand(B, H, W, generator=g, dtype=torch.float64)
    return depth_to_pts3d_cam(depth, K), g


@pytest.mark.parametrize("f", [55.0, 120.0])
def test_exact_focal(f):
    pts, _ = _pointmap(f)
    est = estimate_focal(pts)
    assert est.shape == (2,)
    assert torch.allclose(est, torch.full_like(est, f), rtol=5e-3)
    assert torch.allclose(est, torch.full_like(est, f), rtol=1e-8)  # noise-free: essentially exact


def test_robust_to_outliers():
    f = 80.0
    pts, g = _pointmap(f, seed=1)
    B, H, W, _ = pts.shape
    bad = torch.rand(B, H, W, generator=g) < 0.2
    # outliers: points of the same scene assigned to the wrong pixels (a scrambled pointmap region)
    perm = torch.randperm(H * W, generator=g)
    junk = pts.reshape(B, H * W, 3)[:, perm].reshape(B, H, W, 3)
    pts_bad = torch.where(bad[..., None], junk, pts)
    l2 = estimate_focal(pts_bad, n_iters=0)
    est = estimate_focal(pts_bad)  # default 10 IRLS iterations
    assert torch.allclose(est, torch.full_like(est, f), rtol=5e-3)
    # the L2 initialisation alone is clearly worse: the IRLS is what buys the robustness
    assert ((l2 - f).abs() > 5 * (est - f).abs()).all()


def test_conf_zero_ignores_pixels_and_invalid_z():
    f = 70.0
    pts, g = _pointmap(f, B=1, seed=2)
    conf = torch.ones(pts.shape[:3], dtype=torch.float64)
    corrupted = pts.clone()
    corrupted[:, :10] *= torch.tensor([3.0, 1.0, 1.0], dtype=torch.float64)  # wrong rays in the top rows
    conf[:, :10] = 0
    corrupted[:, 10, :5, 2] = -1.0  # behind the camera: ignored
    est = estimate_focal(corrupted, conf=conf)
    assert abs(float(est) - f) / f < 1e-6


def test_no_valid_pixel_gives_nan():
    pts, _ = _pointmap(60.0, B=2)
    pts[1, ..., 2] = -1.0
    est = estimate_focal(pts)
    assert abs(float(est[0]) - 60.0) < 1e-6 and torch.isnan(est[1])


def test_bad_shape_raises():
    with pytest.raises(ValueError, match="pts3d_cam"):
        estimate_focal(torch.zeros(4, 4, 3))


def test_an_empty_pointmap_warns_on_the_cpu(caplog):
    pts, _ = _pointmap(60.0, B=3)
    pts[0, ..., 2] = -1.0
    pts[2, ..., 2] = float("nan")
    with caplog.at_level(logging.WARNING, logger="endo3r.geometry.focal"):
        est = estimate_focal(pts)
    assert torch.isnan(est[0]) and torch.isnan(est[2]) and abs(float(est[1]) - 60.0) < 1e-6
    assert "2 of 3 pointmaps have no valid off-axis pixel" in caplog.text


def test_off_the_cpu_nothing_is_read_back_to_the_host():
    # a meta tensor has no values: any host read (`if empty.any()`, `int(...)`) raises, as on a GPU it would stall
    pts = torch.zeros(2, 6, 8, 3, device="meta")
    est = estimate_focal(pts, conf=torch.ones(2, 6, 8, device="meta"))
    assert est.shape == (2,) and est.device.type == "meta"
    K = estimate_K(pts, principal_point=HALF_SIZE)  # the losses' caller, with its 60-degree fallback for a NaN focal
    assert K.shape == (2, 3, 3) and K.device.type == "meta"


def test_the_losses_fall_back_to_the_60_degree_focal_for_an_empty_pointmap():
    H, W = 48, 64
    pts, _ = _pointmap(60.0, H=H, W=W, B=2)
    pts[1, ..., 2] = -1.0
    K = estimate_K(pts, principal_point=HALF_SIZE)
    torch.testing.assert_close(K[:, 0, 0], torch.tensor([60.0, focal_base(H, W)], dtype=torch.float64))
    torch.testing.assert_close(K[:, 1, 1], K[:, 0, 0])
    torch.testing.assert_close(K[:, :2, 2], torch.tensor([[W / 2, H / 2]] * 2, dtype=torch.float64))
