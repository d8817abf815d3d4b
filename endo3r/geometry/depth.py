"""Per-frame depth from a global pointmap and the frame's world-to-camera transform (paper Eq. 3)."""

from __future__ import annotations

import torch

__all__ = ["depth_from_pointmap"]


def depth_from_pointmap(pts3d_world: torch.Tensor, T_cw: torch.Tensor) -> torch.Tensor:
    """z-depth of each pixel's point moved into its own camera: D = (T_cw X)_z.

    Args:
        pts3d_world: (B, H, W, 3) pointmaps in world (frame-0) coordinates, mm.
        T_cw: (B, 4, 4) world-to-camera of each frame.

    Returns:
        (B, H, W) depth in mm (negative where a point lies behind the camera).
    """
    if pts3d_world.ndim != 4 or pts3d_world.shape[-1] != 3:
        raise ValueError(f"pts3d_world must have shape (B, H, W, 3), got {tuple(pts3d_world.shape)}")
    B = pts3d_world.shape[0]
    if T_cw.shape != (B, 4, 4):
        raise ValueError(f"T_cw must have shape ({B}, 4, 4), got {tuple(T_cw.shape)}")
    T_cw = T_cw.to(pts3d_world.dtype)
    # only the third row of T_cw matters for z
    r3 = T_cw[:, 2, :3]  # (B, 3)
    return torch.einsum("bhwj,bj->bhw", pts3d_world, r3) + T_cw[:, 2, 3][:, None, None]
