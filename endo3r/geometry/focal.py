"""Focal length of a camera-frame pointmap by Weiszfeld (robust L1) fitting, principal point known.

The model of DUSt3R's `estimate_focal_knowing_depth` (`dust3r/post_process.py`, which the released Endo3R
`demo.py` calls): with centred pixel coordinates c = (u - cx, v - cy) and the normalised rays r = (x/z, y/z)
of the pointmap, find the single focal f (fx = fy) minimising sum_i w_i ||c_i - f r_i||. The L2 solution
initialises; iteratively reweighted least squares with weights 1 / ||c_i - f r_i|| (Weiszfeld's algorithm for
this 1-D problem) makes it robust to outlier pixels.
"""

from __future__ import annotations

import logging
import math

import torch

from endo3r.geometry.camera import pixel_grid

logger = logging.getLogger(__name__)

__all__ = ["estimate_focal", "focal_base"]


def focal_base(H: int, W: int) -> float:
    """Focal of a 60-degree field of view over the larger image side (DUSt3R's reference scale), pixels."""
    return max(H, W) / (2.0 * math.tan(math.radians(30.0)))


def estimate_focal(
    pts3d_cam: torch.Tensor,
    pp: torch.Tensor | tuple[float, float] | None = None,
    conf: torch.Tensor | None = None,
    n_iters: int = 10,
    min_focal: float = 0.0,
    max_focal: float = math.inf,
    eps: float = 1e-8,
) -> torch.Tensor:
    """Estimate one focal per pointmap (fx = fy) by Weiszfeld's algorithm.

    Args:
        pts3d_cam: (B, H, W, 3) points in each image's own camera frame (mm). Pixels with z <= 0 or non-finite
            values are ignored.
        pp: principal point (cx, cy) in pixels, a pair or a (B, 2) tensor; default (W/2, H/2), DUSt3R's and the
            released Endo3R's choice. The project's callers pass the one of the network's convention
            (`ModelConfig.principal_point`, `endo3r.geometry.camera.principal_point_xy`): with this project's pixel
            centres at integers the exact centre is ((W-1)/2, (H-1)/2), half a pixel away.
        conf: optional (B, H, W) non-negative per-pixel weights (e.g. head confidence); 0 drops a pixel.
        n_iters: IRLS iterations after the L2 initialisation.
        min_focal: lower clip, as a multiple of `focal_base(H, W)`.
        max_focal: upper clip, as a multiple of `focal_base(H, W)`.
        eps: floor on residual norms (Weiszfeld weights) and on denominators.

    Returns:
        (B,) focal lengths in pixels; NaN for a pointmap without a single valid pixel (z > 0, finite, conf > 0)
        off the optical axis (the focal is then undetermined). A CPU input logs a warning naming how many; on
        another device nothing is read back to the host (no synchronisation), so the caller checks for NaN.
    """
    if pts3d_cam.ndim != 4 or pts3d_cam.shape[-1] != 3:
        raise ValueError(f"pts3d_cam must have shape (B, H, W, 3), got {tuple(pts3d_cam.shape)}")
    B, H, W, _ = pts3d_cam.shape
    dtype, device = pts3d_cam.dtype, pts3d_cam.device
    if pp is None:
        pp = (W / 2.0, H / 2.0)
    # numbers are built on `device` by torch.tensor, as the default always was: torch.as_tensor of a tuple reached
    # the fake device of tests/model/test_device_placement.py as a data-less tensor
    if isinstance(pp, torch.Tensor):
        pp_t = pp.to(dtype=dtype, device=device)
    else:
        pp_t = torch.tensor(pp, dtype=dtype, device=device)
    pp_t = pp_t.expand(B, 2) if pp_t.ndim == 1 else pp_t
    if pp_t.shape != (B, 2):
        raise ValueError(f"pp must be (cx, cy) or (B, 2), got shape {tuple(pp_t.shape)}")
    if conf is not None and conf.shape != (B, H, W):
        raise ValueError(f"conf must have shape {(B, H, W)}, got {tuple(conf.shape)}")

    centred = pixel_grid(H, W, device=device, dtype=dtype).reshape(1, -1, 2) - pp_t[:, None, :]  # (B, N, 2)
    pts = pts3d_cam.reshape(B, -1, 3)
    z = pts[..., 2]
    valid = torch.isfinite(pts).all(-1) & (z > eps)
    w0 = valid.to(dtype)
    if conf is not None:
        w0 = w0 * conf.reshape(B, -1).clamp_min(0).to(dtype)
    safe_z = torch.where(valid, z, torch.ones_like(z))
    rays = torch.where(valid[..., None], pts[..., :2] / safe_z[..., None], torch.zeros_like(pts[..., :2]))

    def weighted_ls(w: torch.Tensor) -> torch.Tensor:
        num = (w * (rays * centred).sum(-1)).sum(-1)
        den = (w * (rays * rays).sum(-1)).sum(-1)
        return num / den.clamp_min(eps)

    focal = weighted_ls(w0)
    for _ in range(n_iters):
        residual = (centred - focal[:, None, None] * rays).norm(dim=-1)
        focal = weighted_ls(w0 / residual.clamp_min(eps))
    base = focal_base(H, W)
    focal = focal.clamp(min=min_focal * base, max=max_focal * base)
    # No valid pixel, or every valid ray on the optical axis (x = y = 0, e.g. a collapsed pointmap): any focal fits,
    # and the L2 solution's 0 / eps would pass for a measured focal of 0
    empty = (w0.sum(-1) <= 0) | ((w0 * (rays * rays).sum(-1)).sum(-1) <= 0)
    focal = torch.where(empty, torch.full_like(focal, float("nan")), focal)
    # Warn only where looking is free: on an accelerator `empty.any()` would stall the stream once per call (twice
    # per training step, in the losses' `estimate_K`). Every project caller replaces the NaN itself and the one that
    # reads the focal anyway (`endo3r.model.cameras.intrinsics_from_pointmap`, the Reconstructor's cameras) warns.
    if empty.device.type == "cpu" and empty.any():
        # a model output, not bad input (e.g. an untrained network's pointmap behind the camera): the caller decides
        logger.warning(
            "estimate_focal: %d of %d pointmaps have no valid off-axis pixel; focal is NaN", int(empty.sum()), B
        )
    return focal
