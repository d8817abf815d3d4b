"""Epipolar geometry of two posed views: essential / fundamental matrices and the Sampson distance.

The Sampson distance is the first-order approximation of the geometric (reprojection) distance of a
correspondence (x0, x1) to the epipolar constraint x1^T F x0 = 0:

    d = |x1^T F x0| / sqrt((F x0)_1^2 + (F x0)_2^2 + (F^T x1)_1^2 + (F^T x1)_2^2)

This module returns d in **pixels** (not its square, which is what kornia's `sampson_epipolar_distance`
returns by default); the memory policy's threshold `sampson_thresh_px` is in the same unit. For a pure
translation along x (horizontal epipolar lines) a correspondence displaced vertically by delta px has
d = delta / sqrt(2).

The translation is normalised to unit length before building E: the Sampson distance is invariant to the scale
of F, and this keeps the denominators well scaled for any baseline in mm. With no baseline (pure rotation) the
epipolar geometry is undefined; F is then 0 and the distance is reported as 0 (nothing can be rejected).
"""

from __future__ import annotations

import torch

from endo3r.geometry.camera import invert_T

__all__ = ["skew", "relative_pose", "essential_from_poses", "fundamental_from_poses", "sampson_distance"]


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix [v]_x with [v]_x w = v x w.

    Args:
        v: (..., 3).

    Returns:
        (..., 3, 3).
    """
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], dim=-2)


def relative_pose(T_wc0: torch.Tensor, T_wc1: torch.Tensor) -> torch.Tensor:
    """Transform from camera 0 to camera 1 coordinates: X_1 = T_c1c0 X_0.

    Args:
        T_wc0: (..., 4, 4) camera-0-to-world.
        T_wc1: (..., 4, 4) camera-1-to-world.

    Returns:
        (..., 4, 4) T_c1c0 = T_wc1^-1 T_wc0.
    """
    return invert_T(T_wc1) @ T_wc0


def essential_from_poses(T_wc0: torch.Tensor, T_wc1: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Essential matrix with n1^T E n0 = 0 for normalised rays n0, n1 of the same 3D point; unit-norm baseline.

    Args:
        T_wc0: (..., 4, 4) camera-0-to-world.
        T_wc1: (..., 4, 4) camera-1-to-world.
        eps: floor on the baseline norm.

    Returns:
        (..., 3, 3) E = [t]_x R with (R, t) = T_c1c0 and t scaled to unit length (0 for no baseline).
    """
    T = relative_pose(T_wc0, T_wc1)
    R, t = T[..., :3, :3], T[..., :3, 3]
    n = t.norm(dim=-1, keepdim=True)
    t = t / n.clamp_min(eps)
    return skew(t) @ R


def fundamental_from_poses(
    T_wc0: torch.Tensor, T_wc1: torch.Tensor, K0: torch.Tensor, K1: torch.Tensor | None = None
) -> torch.Tensor:
    """Fundamental matrix with x1^T F x0 = 0 for homogeneous pixels x0 (view 0) and x1 (view 1).

    Args:
        T_wc0: (..., 4, 4) camera-0-to-world.
        T_wc1: (..., 4, 4) camera-1-to-world.
        K0: (..., 3, 3) intrinsics of view 0.
        K1: (..., 3, 3) intrinsics of view 1 (default K0).

    Returns:
        (..., 3, 3) F = K1^-T E K0^-1.
    """
    K1 = K0 if K1 is None else K1
    E = essential_from_poses(T_wc0, T_wc1)
    return torch.linalg.inv(K1).transpose(-1, -2) @ E @ torch.linalg.inv(K0)


def sampson_distance(
    uv0: torch.Tensor,
    uv1: torch.Tensor,
    T_wc0: torch.Tensor,
    T_wc1: torch.Tensor,
    K: torch.Tensor,
    K1: torch.Tensor | None = None,
    squared: bool = False,
    eps: float = 1e-12,
) -> torch.Tensor:
    """Sampson distance of pixel correspondences under the fundamental matrix implied by two poses.

    Typical use: uv0 = pixel grid of frame t, uv1 = uv0 + forward flow t -> t+1.

    Args:
        uv0: (B, ..., 2) or (..., 2) pixels in view 0.
        uv1: same shape, the corresponding pixels in view 1.
        T_wc0: (4, 4) or (B, 4, 4) camera-0-to-world.
        T_wc1: (4, 4) or (B, 4, 4) camera-1-to-world.
        K: (3, 3) or (B, 3, 3) intrinsics of view 0 (and of view 1 unless K1 is given).
        K1: optional intrinsics of view 1, same shape rules.
        squared: return d^2 (px^2) instead of d (px).
        eps: floor on the squared denominator; where it binds (F = 0, no baseline) the distance is 0.

    Returns:
        (B, ...) or (...) Sampson distance in pixels (px^2 when `squared`).
    """
    if uv0.shape != uv1.shape or uv0.shape[-1] != 2:
        raise ValueError(f"uv0 and uv1 must have the same shape (..., 2), got {tuple(uv0.shape)}, {tuple(uv1.shape)}")
    F = fundamental_from_poses(T_wc0, T_wc1, K, K1)
    if F.ndim == 3:
        F = F.reshape(F.shape[:1] + (1,) * (uv0.ndim - 2) + (3, 3))
    ones = torch.ones_like(uv0[..., :1])
    x0 = torch.cat([uv0, ones], -1)
    x1 = torch.cat([uv1, ones], -1)
    Fx0 = torch.einsum("...ij,...j->...i", F, x0)
    Ftx1 = torch.einsum("...ji,...j->...i", F, x1)
    num = (x1 * Fx0).sum(-1)
    den = Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2 + Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2
    degenerate = den <= eps
    den = torch.where(degenerate, torch.ones_like(den), den)
    num = torch.where(degenerate, torch.zeros_like(num), num)
    if squared:
        return num**2 / den
    return num.abs() / den.sqrt()
