"""Robust camera pose from 2D-3D correspondences (PnP), e.g. a frame's global pointmap and its pixel grid.

Backend choice, measured on this machine (2 shared CPU cores; 320x256 pixel grid, depth 40-120 mm, random pose,
0.5 px noise, subsampled to 4096 points, 2 px threshold, 10 trials each; camera-centre error median / max):

    outliers   pycolmap (default)                 opencv solvePnPRansac(100 it) + solvePnPRefineLM
    0 %        0.012 / 0.015 mm, 70 ms            0.009 / 0.022 mm, 22 ms
    30 %       0.009 / 0.021 mm, 46 ms            0.008 / 0.015 mm, 34 ms
    50 %       0.011 / 0.021 mm, 60 ms            0.027 / 2.75 mm (one trial failed), 50 ms

pycolmap's `estimate_and_refine_absolute_pose` (P3P in LO-RANSAC with a confidence-driven trial count, then a
robust non-linear refinement on the inliers) is the default because it stays accurate at high outlier ratios,
where the released demo's fixed 100 OpenCV iterations sometimes miss; it costs a few tens of ms more per frame.
`backend="opencv"` (what the released Endo3R demo calls) is kept for speed and for reproducing the release.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import torch

logger = logging.getLogger(__name__)

__all__ = ["solve_pnp", "solve_pnp_pointmap", "PNP_BACKENDS"]

PNP_BACKENDS = ("pycolmap", "opencv")


def _to_numpy(x, name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != len(shape_tail) + 1 or arr.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), got {arr.shape}")
    return arr


def _select(n: int, valid: np.ndarray, conf: np.ndarray | None, max_points: int | None, seed: int) -> np.ndarray:
    """Indices of the correspondences to feed the solver: valid ones, the most confident when too many."""
    idx = np.flatnonzero(valid)
    if max_points is None or idx.size <= max_points:
        return idx
    if conf is not None:
        # most confident first; ties are broken by index, so the choice is deterministic
        order = np.argsort(-conf[idx], kind="stable")
        return np.sort(idx[order[:max_points]])
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(idx, size=max_points, replace=False))


def _pycolmap_pnp(X: np.ndarray, uv: np.ndarray, K: np.ndarray, max_error_px: float, seed: int, image_size):
    import pycolmap

    W, H = image_size if image_size is not None else (int(2 * K[0, 2]) + 1, int(2 * K[1, 2]) + 1)
    camera = pycolmap.Camera(model="PINHOLE", width=int(W), height=int(H), params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(max_error_px)
    est.ransac.random_seed = int(seed)
    est.ransac.confidence = 0.9999
    est.ransac.min_inlier_ratio = 0.05
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.loss_function_scale = float(max_error_px)
    # COLMAP puts pixel centres at +0.5, but uv and K are both in our frame, so the shift cancels out.
    res = pycolmap.estimate_and_refine_absolute_pose(uv, X, camera, est, ref)
    if res is None:
        return None
    T = np.eye(4)
    T[:3, :4] = res["cam_from_world"].matrix()
    return T, np.asarray(res["inlier_mask"], dtype=bool)


def _opencv_pnp(X: np.ndarray, uv: np.ndarray, K: np.ndarray, max_error_px: float, seed: int, iterations: int):
    cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X,
        uv,
        K,
        None,
        iterationsCount=iterations,
        reprojectionError=float(max_error_px),
        confidence=0.9999,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok or inl is None or len(inl) < 4:
        return None
    mask = np.zeros(len(X), dtype=bool)
    mask[inl.ravel()] = True
    rvec, tvec = cv2.solvePnPRefineLM(X[mask], uv[mask], K, None, rvec, tvec)
    # re-score with the refined pose so the returned mask matches the returned pose
    proj, _ = cv2.projectPoints(X, rvec, tvec, K, None)
    mask = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1) <= max_error_px
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T, mask


def solve_pnp(
    pts3d_world,
    uv,
    K,
    conf=None,
    conf_thresh: float | None = None,
    max_error_px: float = 2.0,
    max_points: int | None = 4096,
    backend: str = "pycolmap",
    ransac_iters: int = 100,
    image_size: tuple[int, int] | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Robust world-to-camera pose from 2D-3D correspondences.

    Not differentiable (RANSAC); torch inputs are detached and moved to the CPU.

    Args:
        pts3d_world: (N, 3) world points (mm), numpy or torch.
        uv: (N, 2) pixel coordinates of those points in the image (pixel centres at integers).
        K: (3, 3) intrinsics of that image.
        conf: optional (N,) confidence; with `conf_thresh` points below it are dropped, and when more than
            `max_points` remain the most confident are kept.
        conf_thresh: minimum confidence of a usable correspondence (None: keep all).
        max_error_px: RANSAC inlier threshold on the reprojection error, pixels.
        max_points: subsample to at most this many correspondences (None: use all). RANSAC scoring is linear in
            N, and a 320x256 pointmap has 81920 points; 4096 keeps the pose accuracy well under 0.1 mm.
        backend: "pycolmap" (default) or "opencv" (see the module docstring for why).
        ransac_iters: iteration count for the OpenCV backend (pycolmap stops adaptively).
        image_size: (W, H) for the pycolmap camera; default inferred from the principal point.
        seed: RANSAC / subsampling seed, for reproducible results.

    Returns:
        T_cw: (4, 4) float64 world-to-camera transform.
        inliers: (N,) bool mask over the input correspondences (False for dropped or unused ones).

    Raises:
        ValueError: bad shapes, unknown backend, fewer than 4 usable correspondences, or no pose found.
    """
    X = _to_numpy(pts3d_world, "pts3d_world", (3,))
    p = _to_numpy(uv, "uv", (2,))
    Kn = np.asarray(K.detach().cpu().numpy() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
    if Kn.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {Kn.shape}")
    if len(X) != len(p):
        raise ValueError(f"pts3d_world and uv must have the same N, got {len(X)} and {len(p)}")
    if backend not in PNP_BACKENDS:
        raise ValueError(f"backend must be one of {PNP_BACKENDS}, got {backend!r}")
    c = None
    if conf is not None:
        c = conf.detach().cpu().numpy() if isinstance(conf, torch.Tensor) else np.asarray(conf)
        c = c.astype(np.float64).reshape(-1)
        if c.shape[0] != len(X):
            raise ValueError(f"conf must have shape ({len(X)},), got {c.shape}")
    valid = np.isfinite(X).all(1) & np.isfinite(p).all(1)
    if c is not None and conf_thresh is not None:
        valid &= c >= conf_thresh
    idx = _select(len(X), valid, c, max_points, seed)
    if idx.size < 4:
        raise ValueError(f"solve_pnp needs at least 4 valid correspondences, got {idx.size}")
    Xs, ps = np.ascontiguousarray(X[idx]), np.ascontiguousarray(p[idx])
    if backend == "pycolmap":
        out = _pycolmap_pnp(Xs, ps, Kn, max_error_px, seed, image_size)
    else:
        out = _opencv_pnp(Xs, ps, Kn, max_error_px, seed, ransac_iters)
    if out is None:
        raise ValueError(f"solve_pnp ({backend}): no pose found from {idx.size} correspondences")
    T_cw, inl_sub = out
    inliers = np.zeros(len(X), dtype=bool)
    inliers[idx[inl_sub]] = True
    return T_cw, inliers


def solve_pnp_pointmap(pts3d_world, K, conf=None, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """PnP of one frame's global pointmap against its own pixel grid (the Endo3R camera recovery).

    Args:
        pts3d_world: (H, W, 3) pointmap of the frame in world (frame-0) coordinates.
        K: (3, 3) intrinsics of the frame.
        conf: optional (H, W) confidence.
        **kwargs: forwarded to `solve_pnp`.

    Returns:
        T_cw (4, 4) float64 and the (H, W) inlier mask.
    """
    X = pts3d_world.detach().cpu().numpy() if isinstance(pts3d_world, torch.Tensor) else np.asarray(pts3d_world)
    if X.ndim != 3 or X.shape[-1] != 3:
        raise ValueError(f"pts3d_world must have shape (H, W, 3), got {X.shape}")
    H, W, _ = X.shape
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u, v], -1).reshape(-1, 2).astype(np.float64)
    c = None
    if conf is not None:
        c = conf.detach().cpu().numpy() if isinstance(conf, torch.Tensor) else np.asarray(conf)
        c = c.reshape(-1)
    kwargs.setdefault("image_size", (W, H))
    T_cw, inl = solve_pnp(X.reshape(-1, 3), uv, K, conf=c, **kwargs)
    return T_cw, inl.reshape(H, W)
