"""Gauss-Newton pose on a pointmap (`pose_from_pointmap(backend="gauss_newton")`), the GPU-friendly alternative to
RANSAC PnP for streams: exact on clean data from a nearby start, robust to a moving region, and what the
Reconstructor uses when asked."""

import numpy as np
import pytest
import torch
from _geom_scene import rigid, rot_angle

from endo3r.model.cameras import pose_from_pointmap

H, W = 48, 64
K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])


def world_pointmap(T_wc: np.ndarray, rng) -> np.ndarray:
    """(H, W, 3) world points seen by camera T_wc at every pixel: a bumpy surface 40-60 mm away."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 50 + 5 * np.sin(u / 9) * np.cos(v / 7) + rng.uniform(-1, 1, (H, W))
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    return cam @ T_wc[:3, :3].T + T_wc[:3, 3]


def errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), rot_angle(T_a[:3, :3], T_b[:3, :3])


def test_gauss_newton_recovers_the_pose_from_the_previous_frame():
    rng = np.random.default_rng(0)
    T_prev = rigid(0.05, [0.2, 1, 0.1], [1.0, -0.5, 2.0])
    T_true = T_prev @ rigid(0.02, [1, 0.3, 0], [0.4, 0.2, 0.8])  # one frame of endoscope motion later
    pts = torch.as_tensor(world_pointmap(T_true, rng))[None]
    T = pose_from_pointmap(
        pts, torch.as_tensor(K)[None], backend="gauss_newton", T_wc_init=torch.as_tensor(T_prev)[None], n_iters=8
    )[0].numpy()
    dt, dr = errors(T, T_true)
    assert dt < 1e-3 and dr < 1e-4


def test_gauss_newton_ignores_a_moving_region():
    rng = np.random.default_rng(1)
    T_true = rigid(0.03, [0, 1, 0], [0.5, 0.0, 1.0])
    pts = world_pointmap(T_true, rng)
    pts[10:26, 30:50] += np.array([4.0, -3.0, 2.0])  # an instrument moved independently (10% of the pixels)
    T = pose_from_pointmap(torch.as_tensor(pts)[None], torch.as_tensor(K)[None], backend="gauss_newton", n_iters=10)[
        0
    ].numpy()
    dt, dr = errors(T, T_true)
    assert dt < 0.05 and dr < 1e-3


def test_reconstructor_runs_with_the_gauss_newton_backend():
    from endo3r.model.config import load_model_config
    from endo3r.model.endo3r import Endo3R
    from endo3r.reconstruct import Reconstructor

    torch.manual_seed(0)
    model = Endo3R(load_model_config("tiny"))
    rec = Reconstructor(model, "spann3r", pnp={"backend": "gauss_newton"})
    frames = [np.random.default_rng(i).integers(0, 255, (64, 80, 3), dtype=np.uint8) for i in range(4)]
    results = rec.run(frames)
    assert len(results) == 4
    assert all(np.isfinite(r.T_wc).all() and np.isfinite(r.depth).all() for r in results)


def test_gauss_newton_without_usable_points_raises_instead_of_returning_its_start():
    # Before: zero-weight points left the fit at its start, returned as if it were the pose (and pose_ok stayed True).
    rng = np.random.default_rng(2)
    pts = torch.as_tensor(world_pointmap(np.eye(4), rng))[None]
    Kt = torch.as_tensor(K)[None]
    with pytest.raises(ValueError, match="gauss_newton pose"):
        pose_from_pointmap(torch.full_like(pts, float("nan")), Kt, backend="gauss_newton")
    behind = pts.clone()
    behind[..., 2] *= -1  # the whole surface behind the starting camera: no point can weigh in
    with pytest.raises(ValueError, match="in front of the camera"):
        pose_from_pointmap(behind, Kt, backend="gauss_newton")
    pts[:, :, : W // 2] = float("nan")  # half the view missing (outside the field of view) still gives the pose
    T = pose_from_pointmap(pts, Kt, backend="gauss_newton", n_iters=8)[0].numpy()
    dt, dr = errors(T, np.eye(4))
    assert dt < 1e-3 and dr < 1e-4
