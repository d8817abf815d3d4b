"""Cameras from predicted global pointmaps (after the released Endo3R `demo.py`): Weiszfeld focal, PnP, depth.

The focal comes from frame 0 alone; PnP runs per frame.

The principal point follows the network's convention, `ModelConfig.principal_point` (the checkpoint's record,
`CheckpointFile.principal_point`), the same as its training camera fit (`losses.camera_fit`):

- "half_size", (W/2, H/2), as the authors' inference code (the released Spann3R / Endo3R code, DUSt3R's
  `estimate_focal_knowing_depth`) puts it: the public DUSt3R / MonST3R / Spann3R / Endo3R weights and any file that
  records no convention. It is their inference code's choice, not their training geometry: DUSt3R's rescale applies
  a COLMAP-convention crop matrix, which moves cx to W'/2 - 0.5 (1 - s) for an image rescaled by s, between W'/2 and
  (W' - 1)/2 for a downscale and nearer (W' - 1)/2 below s = 1/2.
- "pixel_centre", ((W - 1)/2, (H - 1)/2), the exact image centre in this project's pixel coordinates (pixel centres
  at integers, shared by the synthetic generator, rectification, `fit_image` and the training GT, whose principal
  points lie near it, not on it): networks this project trains. Half a pixel of principal point is up to a 0.7 px
  reprojection offset; on depth its effect is small and mixed. The demo weights (both trained on L_conf alone,
  which fits no camera) run at pixel_centre instead of half_size: the shipped 80x64 ones changed depth AbsRel by
  -0.0014, -0.0007, -0.0014 and -0.0017 on four clips; with the demo160 ones (160x128) 6 of 12 clips got worse,
  the seeds 104-111 mean AbsRel stayed at 0.0523 and their mean ATE went from 2.048 to 2.030 mm
  (bench/results/memory_ablation_160_seeds104-111.json), while the 24-frame demo clip's ATE went from 0.312 to
  0.331 mm (bench/results/demo160_demo_summary.json). The convention is chosen to match the cameras the training
  fits, not for a measured gain.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from endo3r.geometry import depth_from_pointmap, estimate_focal, focal_base, solve_pnp_pointmap
from endo3r.geometry.camera import principal_point_xy
from endo3r.geometry.pose_gn import fit_T_cw

logger = logging.getLogger(__name__)


def intrinsics_from_pointmap(
    pts3d_cam: torch.Tensor, conf: torch.Tensor | None = None, *, principal_point: str
) -> torch.Tensor:
    """K with the Weiszfeld focal (fx = fy) about the principal point of the network's convention.

    Args:
        pts3d_cam: (B, H, W, 3) pointmap in the frame's own camera (frame 0's global pointmap).
        conf: optional (B, H, W) weights.
        principal_point: a `endo3r.geometry.camera.PRINCIPAL_POINTS` name, the network's
            `ModelConfig.principal_point` (required: the convention is the weights', never a default here).

    Returns:
        (B, 3, 3) float64 intrinsics at (H, W).
    """
    b, h, w, _ = pts3d_cam.shape
    cx, cy = principal_point_xy(principal_point, h, w)
    f = estimate_focal(pts3d_cam.detach().double(), pp=(cx, cy), conf=None if conf is None else conf.detach().double())
    bad = ~torch.isfinite(f) | (f <= 0)
    if bad.any():  # e.g. an untrained network's pointmap behind the camera; a 60-degree FOV keeps things running
        logger.warning("focal estimation failed for %d of %d pointmaps; using the 60-degree default", int(bad.sum()), b)
        f = torch.where(bad, torch.full_like(f, focal_base(h, w)), f)
    K = torch.zeros(b, 3, 3, dtype=torch.float64, device=pts3d_cam.device)
    K[:, 0, 0], K[:, 1, 1] = f, f
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = cx, cy, 1.0
    return K


PNP_FIXED_ARGS = ("pts3d_world", "uv", "K", "conf", "T_wc_init", "pnp_kwargs")
"""Arguments of `pose_from_pointmap` / `solve_pnp` that the caller supplies per frame, never a `pnp` option."""


def check_pnp_options(pnp: dict | None) -> dict:
    """The `pnp` options of `pose_from_pointmap` (a reconstruct / eval `pnp.*` key), checked once up front.

    A per-frame PnP failure keeps the previous camera, so a misspelt backend or key must fail here instead of
    silently freezing every camera of a run.

    Raises:
        ValueError: an unknown backend or key, naming the valid ones.
    """
    import inspect

    from endo3r.geometry.pnp import PNP_BACKENDS, solve_pnp

    pnp = dict(pnp or {})
    backends = (*PNP_BACKENDS, "gauss_newton")
    backend = pnp.get("backend", "pycolmap")
    if backend not in backends:
        raise ValueError(f"pnp.backend={backend!r}: expected one of {list(backends)}")
    # each backend reads its own keys: one it ignores would be as silent as a misspelt one
    gn_only = {"T_wc_init", "stride", "n_iters"} - set(PNP_FIXED_ARGS)
    own = {n for n in inspect.signature(pose_from_pointmap).parameters if n not in PNP_FIXED_ARGS}
    if backend == "gauss_newton":
        valid = own
    else:
        ransac = {n for n in inspect.signature(solve_pnp).parameters if n not in PNP_FIXED_ARGS}
        valid = (own - gn_only) | ransac
    unknown = sorted(set(map(str, pnp)) - valid)
    if unknown:
        raise ValueError(f"pnp: key(s) {unknown} are not read by pnp.backend={backend}; its keys are {sorted(valid)}")
    return pnp


def pose_from_pointmap(
    pts3d_world: torch.Tensor,
    K: torch.Tensor,
    conf: torch.Tensor | None = None,
    backend: str = "pycolmap",
    T_wc_init: torch.Tensor | None = None,
    stride: int = 4,
    n_iters: int = 6,
    **pnp_kwargs,
) -> torch.Tensor:
    """Camera-to-world of each frame by robust PnP of its global pointmap against its pixel grid.

    Args:
        pts3d_world: (B, H, W, 3) pointmaps in frame-0 coordinates.
        K: (B, 3, 3) intrinsics.
        conf: optional (B, H, W) confidence (forwarded to `solve_pnp`, e.g. with `conf_thresh`; weights the
            Gauss-Newton fit).
        backend: "pycolmap" / "opencv" (RANSAC + refinement on the CPU, `endo3r.geometry.solve_pnp`) or
            "gauss_newton" (`endo3r.geometry.pose_gn.fit_T_cw` on the pointmap's device, warm-started from
            `T_wc_init`: for a video stream, where consecutive cameras are close). Measured on one CPU core at
            320x256 (a clean pointmap): pycolmap 24 ms, gauss_newton (stride 4, 6 steps) 24 ms; the point of
            gauss_newton is that it stays on the GPU with the network (not yet measured on a GPU).
        T_wc_init: (B, 4, 4) starting camera-to-world of the Gauss-Newton fit (default identity).
        stride: Gauss-Newton uses every `stride`-th pixel each way.
        n_iters: Gauss-Newton steps.
        **pnp_kwargs: forwarded to `endo3r.geometry.solve_pnp`.

    Returns:
        (B, 4, 4) float64 `T_wc`.
    """
    if backend == "gauss_newton":
        return _pose_gauss_newton(pts3d_world, K, conf, T_wc_init, stride, n_iters)
    out = []
    for i in range(pts3d_world.shape[0]):
        T_cw, _ = solve_pnp_pointmap(
            pts3d_world[i], K[i], None if conf is None else conf[i], backend=backend, **pnp_kwargs
        )
        out.append(np.linalg.inv(T_cw))
    return torch.as_tensor(np.stack(out), dtype=torch.float64, device=pts3d_world.device)


def _pose_gauss_newton(pts3d_world, K, conf, T_wc_init, stride: int, n_iters: int) -> torch.Tensor:
    b, h, w, _ = pts3d_world.shape
    pts = pts3d_world.detach()[:, ::stride, ::stride].double()
    hs, ws = pts.shape[1:3]
    v, u = torch.meshgrid(
        torch.arange(0, h, stride, dtype=torch.float64, device=pts.device),
        torch.arange(0, w, stride, dtype=torch.float64, device=pts.device),
        indexing="ij",
    )
    uv = torch.stack([u, v], -1).reshape(1, hs * ws, 2).expand(b, -1, -1)
    finite = torch.isfinite(pts).all(-1).reshape(b, -1)
    weights = finite.double()
    if conf is not None:
        weights = weights * conf.detach()[:, ::stride, ::stride].reshape(b, -1).double().clamp_min(0)
    pts = torch.where(finite[..., None], pts.reshape(b, -1, 3), torch.zeros_like(pts.reshape(b, -1, 3)))
    T_init = None if T_wc_init is None else torch.linalg.inv(T_wc_init.to(pts.device, torch.float64))
    with torch.no_grad():
        T_cw = fit_T_cw(pts, uv, weights, K.to(pts.device).double(), T_init=T_init, n_iters=n_iters, n_plain=2)
    # Points with no weight or behind the camera never move the fit, so without enough of them it returns its start
    # unchanged, which would pass for a pose. Fail as the RANSAC backends do (the caller keeps the last camera and
    # flags the frame); one host sync covers this and the divergence check.
    z = torch.einsum("bj,bnj->bn", T_cw[:, 2, :3], pts) + T_cw[:, 2, 3:]
    usable = ((weights > 0) & (z > 0)).sum(-1)
    bad = ~torch.isfinite(T_cw).flatten(1).all(-1) | (usable < 4)
    if bad.any():
        raise ValueError(
            f"gauss_newton pose: no pose for batch items {torch.nonzero(bad)[:, 0].tolist()} (non-finite fit, or "
            f"fewer than 4 weighted points in front of the camera: {usable.tolist()} of {pts.shape[1]} sampled)"
        )
    return torch.linalg.inv(T_cw)


def depth_from_global(pts3d_world: torch.Tensor, T_wc: torch.Tensor) -> torch.Tensor:
    """z-depth (B, H, W) of each frame's global pointmap (B, H, W, 3) in its own camera `T_wc` (B, 4, 4)."""
    return depth_from_pointmap(pts3d_world.detach().double(), torch.linalg.inv(T_wc.double()))
