"""Projection / unprojection, rigid transforms and K rescaling against analytic values."""

import math

import pytest
import torch

from endo3r.geometry.camera import (
    HALF_SIZE,
    PIXEL_CENTRE,
    check_principal_point,
    depth_to_pts3d_cam,
    invert_T,
    pixel_grid,
    principal_point_xy,
    project,
    project_world,
    rescale_K,
    transform_points,
    unproject,
)


def _K(f=200.0, cx=40.0, cy=30.0, dtype=torch.float64):
    return torch.tensor([[f, 0, cx], [0, f * 1.1, cy], [0, 0, 1]], dtype=dtype)


def _rigid(angle, axis, t, dtype=torch.float64):
    axis = torch.tensor(axis, dtype=dtype)
    axis = axis / axis.norm()
    Kx = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=dtype)
    R = torch.eye(3, dtype=dtype) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx
    T = torch.eye(4, dtype=dtype)
    T[:3, :3] = R
    T[:3, 3] = torch.tensor(t, dtype=dtype)
    return T


def test_project_known_point():
    K = _K()
    uv = project(torch.tensor([[10.0, -5.0, 100.0]], dtype=torch.float64), K)
    assert torch.allclose(uv, torch.tensor([[200 * 0.1 + 40, 220 * -0.05 + 30]], dtype=torch.float64))


def test_unproject_project_roundtrip_batched():
    K = torch.stack([_K(), _K(f=150.0, cx=31.5, cy=23.5)])
    depth = torch.rand(2, 6, 8, dtype=torch.float64) * 50 + 20
    pts = depth_to_pts3d_cam(depth, K)
    assert pts.shape == (2, 6, 8, 3)
    assert torch.allclose(pts[..., 2], depth)
    uv = project(pts, K)
    assert torch.allclose(uv, pixel_grid(6, 8, dtype=torch.float64).expand(2, 6, 8, 2), atol=1e-10)
    back = unproject(uv, depth, K)
    assert torch.allclose(back, pts, atol=1e-10)


def test_invert_and_transform():
    T = _rigid(0.3, [1, 2, 3], [5.0, -2.0, 7.0])
    Ti = invert_T(T)
    assert torch.allclose(Ti @ T, torch.eye(4, dtype=torch.float64), atol=1e-12)
    p = torch.randn(5, 3, dtype=torch.float64)
    assert torch.allclose(transform_points(Ti, transform_points(T, p)), p, atol=1e-12)
    # batched T against (B, N, 3)
    Tb = torch.stack([T, Ti])
    pb = torch.randn(2, 4, 3, dtype=torch.float64)
    out = transform_points(Tb, pb)
    assert torch.allclose(out[1], pb[1] @ Ti[:3, :3].T + Ti[:3, 3])


def test_project_world_matches_camera_projection():
    K = _K()
    T_wc = _rigid(0.2, [0, 1, 0], [3.0, 1.0, -4.0])
    pts_cam = torch.tensor([[1.0, 2.0, 50.0], [-3.0, 0.5, 80.0]], dtype=torch.float64)
    pts_world = transform_points(T_wc, pts_cam)
    uv, z = project_world(pts_world, invert_T(T_wc), K)
    assert torch.allclose(uv, project(pts_cam, K))
    assert torch.allclose(z, pts_cam[:, 2])


def test_rescale_K_keeps_pixel_rays():
    """A ray through the centre of source pixel (u, v) passes through the corresponding resized location."""
    K = _K(cx=39.5, cy=29.5)  # centred principal point for an 80x60 image
    K2 = rescale_K(K, (80, 60), (40, 30))
    assert math.isclose(float(K2[0, 0]), 100.0) and math.isclose(float(K2[1, 1]), 110.0)
    # the image centre stays the image centre (19.5, 14.5 at 40x30)
    assert math.isclose(float(K2[0, 2]), 19.5) and math.isclose(float(K2[1, 2]), 14.5)
    # a 2x2 block of source pixels averages to one target pixel: the block centre is the target pixel
    p = torch.tensor([[3.0, 5.0, 60.0]], dtype=torch.float64)
    u_src = project(p, K)
    u_dst = project(p, K2)
    assert torch.allclose(u_dst, (u_src + 0.5) / 2 - 0.5)


def test_principal_point_conventions_and_the_one_check_of_their_name():
    assert principal_point_xy(PIXEL_CENTRE, 4, 6) == (2.5, 1.5)
    assert principal_point_xy(HALF_SIZE, 4, 6) == (3.0, 2.0)
    assert check_principal_point(HALF_SIZE, "model.principal_point") == HALF_SIZE
    with pytest.raises(ValueError) as err:
        check_principal_point("W/2", "a.pth: its model config records principal_point")
    assert str(err.value) == (
        "a.pth: its model config records principal_point='W/2': expected one of ['pixel_centre', 'half_size']"
    )
    with pytest.raises(ValueError, match=r"^principal_point='centre': expected one of"):
        principal_point_xy("centre", 4, 6)
