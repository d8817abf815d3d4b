"""Cameras from predicted global pointmaps (DESIGN §6): Weiszfeld focal from frame 0, PnP per frame, depth."""

from __future__ import annotations

import logging

import numpy as np
import torch

from endo3r.geometry import depth_from_pointmap, estimate_focal, focal_base, solve_pnp_pointmap

logger = logging.getLogger(__name__)


def intrinsics_from_pointmap(pts3d_cam: torch.Tensor, conf: torch.Tensor | None = None) -> torch.Tensor:
    """K with the Weiszfeld focal (fx = fy) and the principal point at the image centre (W/2, H/2).

    Args:
        pts3d_cam: (B, H, W, 3) pointmap in the frame's own camera (frame 0's global pointmap).
        conf: optional (B, H, W) weights.

    Returns:
        (B, 3, 3) float64 intrinsics at (H, W).
    """
    b, h, w, _ = pts3d_cam.shape
    f = estimate_focal(pts3d_cam.detach().double(), pp=None, conf=None if conf is None else conf.detach().double())
    bad = ~torch.isfinite(f) | (f <= 0)
    if bad.any():  # e.g. an untrained network's pointmap behind the camera; a 60-degree FOV keeps things running
        logger.warning("focal estimation failed for %d of %d pointmaps; using the 60-degree default", int(bad.sum()), b)
        f = torch.where(bad, torch.full_like(f, focal_base(h, w)), f)
    K = torch.zeros(b, 3, 3, dtype=torch.float64, device=pts3d_cam.device)
    K[:, 0, 0], K[:, 1, 1] = f, f
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = w / 2.0, h / 2.0, 1.0
    return K


def pose_from_pointmap(
    pts3d_world: torch.Tensor, K: torch.Tensor, conf: torch.Tensor | None = None, **pnp_kwargs
) -> torch.Tensor:
    """Camera-to-world of each frame by robust PnP of its global pointmap against its pixel grid.

    Args:
        pts3d_world: (B, H, W, 3) pointmaps in frame-0 coordinates.
        K: (B, 3, 3) intrinsics.
        conf: optional (B, H, W) confidence (forwarded to `solve_pnp`, e.g. with `conf_thresh`).
        **pnp_kwargs: forwarded to `endo3r.geometry.solve_pnp`.

    Returns:
        (B, 4, 4) float64 `T_wc`.
    """
    out = []
    for i in range(pts3d_world.shape[0]):
        T_cw, _ = solve_pnp_pointmap(pts3d_world[i], K[i], None if conf is None else conf[i], **pnp_kwargs)
        out.append(np.linalg.inv(T_cw))
    return torch.as_tensor(np.stack(out), dtype=torch.float64, device=pts3d_world.device)


def depth_from_global(pts3d_world: torch.Tensor, T_wc: torch.Tensor) -> torch.Tensor:
    """z-depth (B, H, W) of each frame's global pointmap (B, H, W, 3) in its own camera `T_wc` (B, 4, 4)."""
    return depth_from_pointmap(pts3d_world.detach().double(), torch.linalg.inv(T_wc.double()))
