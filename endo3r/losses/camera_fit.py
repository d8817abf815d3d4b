"""Differentiable cameras for the self-supervised losses: K from frame 0's pointmap, `T_cw` by unrolled Gauss-Newton.

The inference path (`endo3r.model.cameras`) uses pycolmap/OpenCV PnP, which cuts the gradient. The losses need
cameras that are functions of the predicted pointmaps, so here:

- `estimate_K`: focal by Weiszfeld (`endo3r.geometry.estimate_focal`, plain differentiable torch) on frame 0's
  pointmap, which *is* a camera-frame pointmap because the world is frame 0; principal point of the network's
  convention (`ModelConfig.principal_point`, the same as at inference: `endo3r.model.cameras`).
- `fit_T_cw` (`endo3r.geometry.pose_gn`, shared with streaming inference): world-to-camera transform by
  unrolled, robustly weighted Gauss-Newton on the reprojection error (why not DLT: see that module).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from endo3r.geometry import estimate_focal, focal_base
from endo3r.geometry.camera import principal_point_xy
from endo3r.geometry.pose_gn import fit_T_cw

logger = logging.getLogger(__name__)

__all__ = ["CameraFit", "estimate_K", "fit_T_cw"]


@dataclass
class CameraFit:
    """How a loss term fits each frame's camera to the predicted pointmap (unrolled Gauss-Newton, `fit_T_cw`)."""

    iters: int = 12
    """Gauss-Newton steps of each frame's fit."""
    plain_iters: int = 3
    """Leading unweighted steps before the robust (Geman-McClure) reweighting."""
    robust_px: float = 0.5
    """Smallest Geman-McClure scale, pixels (it grows to the residuals' MAD scale)."""
    stride: int = 2
    """Fit on every n-th pixel in each direction: 6 unknowns need few points, and the unrolled fit's memory grows
    with the point count (the loss itself uses every pixel)."""

    def __post_init__(self) -> None:
        if self.iters < 1 or not 0 <= self.plain_iters <= self.iters or self.stride < 1 or not self.robust_px > 0:
            raise ValueError(
                f"CameraFit: expected iters >= 1, 0 <= plain_iters <= iters, stride >= 1, robust_px > 0; got {self}"
            )

    def __call__(self, X: torch.Tensor, uv: torch.Tensor, w: torch.Tensor, K: torch.Tensor, T_init=None):
        """`fit_T_cw(X, uv, w, K, T_init)` with this fit's settings: (b, P, 3), (b, P, 2), (b, P), (b, 3, 3)."""
        return fit_T_cw(
            X, uv, w, K, T_init=T_init, n_iters=self.iters, n_plain=self.plain_iters, robust_px=self.robust_px
        )


def estimate_K(
    pts3d_frame0: torch.Tensor, min_focal: float = 0.1, max_focal: float = 10.0, *, principal_point: str
) -> torch.Tensor:
    """Intrinsics from frame 0's predicted pointmap, differentiable in the pointmap.

    Args:
        pts3d_frame0: (B, H, W, 3) frame 0's pointmap (its own camera frame = the world).
        min_focal: lower focal clip as a multiple of `focal_base(H, W)` (keeps a bad prediction finite).
        max_focal: upper focal clip, same unit.
        principal_point: a `endo3r.geometry.camera.PRINCIPAL_POINTS` name, the trained network's
            `ModelConfig.principal_point` (required: the convention is the weights', never a default here).

    Returns:
        (B, 3, 3) K with fx = fy = the Weiszfeld focal about that principal point, dtype of the input.
    """
    if pts3d_frame0.ndim != 4 or pts3d_frame0.shape[-1] != 3:
        raise ValueError(f"pts3d_frame0 must have shape (B, H, W, 3), got {tuple(pts3d_frame0.shape)}")
    B, H, W, _ = pts3d_frame0.shape
    pp = principal_point_xy(principal_point, H, W)
    f = estimate_focal(pts3d_frame0, pp=pp, min_focal=min_focal, max_focal=max_focal)
    # a pointmap entirely behind the camera (untrained network): a 60-degree FOV keeps the loss finite. Unconditional,
    # as `if bad.any()` would cost a device synchronisation per call (twice per training step)
    f = torch.where(torch.isfinite(f), f, torch.full_like(f, focal_base(H, W)))
    zeros, ones = torch.zeros_like(f), torch.ones_like(f)
    cx, cy = torch.full_like(f, pp[0]), torch.full_like(f, pp[1])
    rows = [torch.stack([f, zeros, cx], -1), torch.stack([zeros, f, cy], -1), torch.stack([zeros, zeros, ones], -1)]
    return torch.stack(rows, dim=-2)
