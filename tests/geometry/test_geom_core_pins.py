"""Pins of core geometry behaviour the other geometry tests leave open: an anisotropic resize of K, and the
Gauss-Newton pose when the camera is far from the world's orientation (every other GN test starts near identity,
where a right- instead of left-multiplied rotation update, or a T_wc warm start used as T_cw, barely shows)."""

import numpy as np
import torch
from _geom_scene import rigid

from endo3r.geometry.camera import project, rescale_K
from endo3r.geometry.pose_gn import fit_T_cw
from endo3r.model.cameras import pose_from_pointmap

H, W = 24, 32
K_NP = np.array([[40.0, 0.0, 15.5], [0.0, 44.0, 11.5], [0.0, 0.0, 1.0]])


def test_rescale_K_scales_each_axis_by_its_own_factor():
    # 80x60 -> 40x20: sx = 1/2, sy = 1/3; a pixel-centre u maps to s (u + 0.5) - 0.5 on each axis independently
    K = torch.tensor([[100.0, 0.0, 39.5], [0.0, 110.0, 29.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K2 = rescale_K(K, (80, 60), (40, 20))
    expected = torch.tensor(
        [[50.0, 0.0, 0.5 * 40.0 - 0.5], [0.0, 110.0 / 3.0, 30.0 / 3.0 - 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64
    )
    torch.testing.assert_close(K2, expected, rtol=0, atol=1e-12)
    # the same statement through projection: a 3D point lands on the mapped pixel of the resized image
    pts = torch.tensor([[3.0, -5.0, 60.0], [-20.0, 7.0, 35.0]], dtype=torch.float64)
    uv, uv2 = project(pts, K), project(pts, K2)
    scale = torch.tensor([0.5, 1.0 / 3.0], dtype=torch.float64)
    torch.testing.assert_close(uv2, scale * (uv + 0.5) - 0.5, rtol=0, atol=1e-10)


def _world_pointmap(T_wc: np.ndarray) -> np.ndarray:
    """(H, W, 3) world points seen by T_wc: a smooth bumpy surface 45-55 mm in front of the camera."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 50.0 + 5.0 * np.sin(u / 5.0) * np.cos(v / 4.0)
    cam = np.stack([(u - K_NP[0, 2]) / K_NP[0, 0] * z, (v - K_NP[1, 2]) / K_NP[1, 1] * z, z], -1)
    return cam @ T_wc[:3, :3].T + T_wc[:3, 3]


# A camera 1.1 rad away from the world's orientation, and a warm start one small endoscope step away from it.
T_TRUE = rigid(1.1, [0.3, 1.0, -0.2], [12.0, -4.0, 7.0])
T_START = T_TRUE @ rigid(0.03, [1.0, 0.2, 0.4], [0.6, -0.3, 0.5])


def test_gauss_newton_fit_converges_from_a_start_far_from_the_world_orientation():
    """fit_T_cw on exact correspondences, started near the answer but far from identity: exact to float64."""
    pts = torch.as_tensor(_world_pointmap(T_TRUE)).reshape(1, -1, 3)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    uv = torch.as_tensor(np.stack([u, v], -1)).reshape(1, -1, 2)
    T_cw = fit_T_cw(
        pts,
        uv,
        torch.ones(1, H * W, dtype=torch.float64),
        torch.as_tensor(K_NP)[None],
        T_init=torch.as_tensor(np.linalg.inv(T_START))[None],
        n_iters=8,
    )[0].numpy()
    T_cw_true = np.linalg.inv(T_TRUE)
    assert np.abs(T_cw[:3, 3] - T_cw_true[:3, 3]).max() < 1e-6
    # matrix entries, not rot_angle: its arccos resolves no angle below ~1e-6 rad
    assert np.abs(T_cw[:3, :3] - T_cw_true[:3, :3]).max() < 1e-9


def test_gauss_newton_pose_warm_started_with_the_previous_T_wc():
    """pose_from_pointmap takes a camera-to-world warm start; far from identity it must still land on T_wc."""
    pts = torch.as_tensor(_world_pointmap(T_TRUE))[None]
    T_wc = pose_from_pointmap(
        pts,
        torch.as_tensor(K_NP)[None],
        backend="gauss_newton",
        T_wc_init=torch.as_tensor(T_START)[None],
        stride=1,
        n_iters=8,
    )[0].numpy()
    assert np.linalg.norm(T_wc[:3, 3] - T_TRUE[:3, 3]) < 1e-6
    assert np.abs(T_wc[:3, :3] - T_TRUE[:3, :3]).max() < 1e-9
