"""Robust PnP: exact recovery without noise, bounded errors with pixel noise and outliers."""

import numpy as np
import pytest
import torch
from _geom_scene import rigid, rot_angle

from endo3r.geometry.pnp import solve_pnp, solve_pnp_pointmap

H, W = 48, 64
K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])


def _scene(seed=0):
    """World pointmap of a bumpy surface seen by a camera with a known T_cw, plus its pixel grid."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u, v], -1).reshape(-1, 2).astype(np.float64)
    z = 50 + 10 * np.sin(uv[:, 0] / 9.0) * np.cos(uv[:, 1] / 7.0) + rng.uniform(-3, 3, len(uv))
    Xc = np.c_[(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z]
    T_cw = rigid(0.25, [0.3, -1.0, 0.2], [4.0, -7.0, 12.0])
    T_wc = np.linalg.inv(T_cw)
    Xw = Xc @ T_wc[:3, :3].T + T_wc[:3, 3]
    return Xw, uv, T_cw, rng


def _errors(T_est, T_true):
    c_est, c_true = np.linalg.inv(T_est)[:3, 3], np.linalg.inv(T_true)[:3, 3]
    return float(np.linalg.norm(c_est - c_true)), rot_angle(T_est[:3, :3], T_true[:3, :3])


@pytest.mark.parametrize("backend", ["pycolmap", "opencv"])
def test_exact_pose(backend):
    Xw, uv, T_cw, _ = _scene()
    T, inl = solve_pnp(Xw, uv, K, backend=backend)
    dt, dr = _errors(T, T_cw)
    assert dt < 1e-3 and dr < 1e-4
    assert inl.mean() > 0.99


@pytest.mark.parametrize("backend", ["pycolmap", "opencv"])
def test_noise_and_outliers_bounded(backend):
    Xw, uv, T_cw, rng = _scene(seed=1)
    results = []
    for sigma, frac in [(0.3, 0.2), (1.0, 0.3)]:
        noisy = uv + rng.normal(0, sigma, uv.shape)
        bad = rng.random(len(uv)) < frac
        noisy[bad] = rng.uniform([0, 0], [W, H], (int(bad.sum()), 2))
        T, inl = solve_pnp(Xw, noisy, K, backend=backend)
        dt, dr = _errors(T, T_cw)
        results.append((dt, dr))
        # bounded, proportional to the pixel noise: at ~50 mm depth and a 56-degree field of view (3072 points)
        # 1 px of noise costs at most 0.5 mm of camera position and 0.46 degrees
        assert dt < 0.5 * sigma and dr < 8e-3 * sigma
        # the inlier mask finds the outliers: few outliers kept, most inliers kept
        assert inl[bad].mean() < 0.15 and inl[~bad].mean() > 0.8
    # graceful: more noise gives a larger but still bounded error
    assert results[1][0] > results[0][0]


def test_pointmap_and_conf_selection():
    Xw, uv, T_cw, rng = _scene(seed=2)
    pm = Xw.reshape(H, W, 3).copy()
    conf = np.full((H, W), 3.0)
    pm[:8] += 25.0  # corrupt the top rows, but mark them unconfident
    conf[:8] = 1.0
    T, inl = solve_pnp_pointmap(torch.as_tensor(pm), K, conf=torch.as_tensor(conf), conf_thresh=2.0)
    dt, dr = _errors(T, T_cw)
    assert dt < 1e-3 and dr < 1e-4
    assert inl.shape == (H, W) and not inl[:8].any()


def test_errors():
    Xw, uv, _, _ = _scene()
    with pytest.raises(ValueError, match="at least 4"):
        solve_pnp(Xw[:3], uv[:3], K)
    with pytest.raises(ValueError, match="backend"):
        solve_pnp(Xw, uv, K, backend="magic")
    with pytest.raises(ValueError, match="uv"):
        solve_pnp(Xw, uv[:, :1], K)
