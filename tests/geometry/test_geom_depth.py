"""Depth from a global pointmap equals the rendering depth of each camera."""

import pytest
import torch
from _geom_scene import rigid, to_t

from endo3r.geometry.camera import depth_to_pts3d_cam, invert_T, transform_points
from endo3r.geometry.depth import depth_from_pointmap


def test_depth_roundtrip_and_gradcheck():
    K = torch.tensor([[50.0, 0, 8.0], [0, 50.0, 6.0], [0, 0, 1]], dtype=torch.float64)
    depth = 20 + 30 * torch.rand(2, 12, 16, dtype=torch.float64)
    T_wc = torch.stack([to_t(rigid(0.1, [0, 1, 0], [1, 2, 3])), to_t(rigid(-0.3, [1, 0, 1], [-4, 0, 9]))])
    pts_cam = depth_to_pts3d_cam(depth, K)
    pts_world = transform_points(T_wc, pts_cam)
    out = depth_from_pointmap(pts_world, invert_T(T_wc))
    assert out.shape == (2, 12, 16)
    assert torch.allclose(out, depth, atol=1e-10)
    small = pts_world[:, :2, :3].clone().requires_grad_()
    T_cw = invert_T(T_wc).clone().requires_grad_()
    assert torch.autograd.gradcheck(depth_from_pointmap, (small, T_cw))


def test_shape_errors():
    with pytest.raises(ValueError, match="T_cw"):
        depth_from_pointmap(torch.zeros(2, 3, 4, 3), torch.eye(4).expand(1, 4, 4))
