"""Robust camera pose from 2D-3D correspondences (PnP), e.g. a frame's global pointmap and its pixel grid.

Backend choice, measured on this machine (2 shared CPU cores; 320x256 pixel grid, depth 40-120 mm, random pose,
0.5 px noise, subsampled to 4096 points, 2 px threshold, 10 trials each; camera-centre error median / max):

    outliers   pycolmap (default)             pycolmap, one stage, 10000 trials   opencv solvePnPRansac(100 it) + LM
    0 %        0.018 / 0.056 mm,   44 ms      0.019 / 0.057 mm,   67 ms           0.020 / 0.053 mm, 25 ms
    30 %       0.029 / 0.070 mm,   40 ms      0.029 / 0.070 mm,   57 ms           0.030 / 0.063 mm, 35 ms
    50 %       0.038 / 0.073 mm,   33 ms      0.038 / 0.074 mm,   57 ms           0.039 / 0.414 mm, 44 ms
    70 %       0.036 / 0.092 mm,  111 ms      0.035 / 0.095 mm,  179 ms           25 / 123 mm,      85 ms
    90 %       47 / 116 mm,        82 ms      0.094 / 0.136 mm, 1147 ms           fails,            69 ms

pycolmap (P3P in LO-RANSAC with a confidence-driven trial count, then a robust non-linear refinement on the
inliers) is the default because it stays accurate at high outlier ratios, where the released demo's fixed 100
OpenCV iterations miss. Its RANSAC runs on 1024 of the points and at most 1000 trials (`ransac_points`,
`max_trials`), then the refinement uses the inliers among all 4096: the same accuracy up to 70 % outliers at
a bounded cost. COLMAP's own cap (10000 trials) cost ~1.5 s per frame on an untrained network's pointmap (almost
no inliers) and is what a > 80 % outlier frame needs; pass `max_trials=10000` for offline evaluation if such
frames matter. `backend="opencv"` (what the released Endo3R demo calls) is kept for speed and for reproducing
the release.
"""

from __future__ import annotations

import functools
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


def _select(valid: np.ndarray, max_points: int | None, seed: int) -> np.ndarray:
    """Indices of the correspondences to feed the solver: the valid ones, a uniform random `max_points` of them when
    there are more.

    Uniform, not the most confident: a network's confidence is high in whole regions (well-textured, near tissue),
    so its top points crowd one part of the image and the pose loses the leverage of the rest. On the demo clip the
    most confident 4096 of 81920 points gave twice the camera error of a uniform 4096 (ATE 0.52 vs 0.26 mm, the
    same as using all of them); `conf_thresh` is the way to drop points the network doubts.
    """
    idx = np.flatnonzero(valid)
    if max_points is None or idx.size <= max_points:
        return idx
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(idx, size=max_points, replace=False))


def _pycolmap_camera(K: np.ndarray, image_size):
    import pycolmap

    W, H = image_size if image_size is not None else (int(2 * K[0, 2]) + 1, int(2 * K[1, 2]) + 1)
    # COLMAP puts pixel centres at +0.5, but uv and K are both in our frame, so the shift cancels out.
    return pycolmap.Camera(model="PINHOLE", width=int(W), height=int(H), params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def _pycolmap_ransac(X, uv, camera, max_error_px: float, seed: int, max_trials: int):
    """LO-RANSAC (P3P) pose, without the final non-linear refinement; (result dict or None)."""
    import pycolmap

    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(max_error_px)
    est.ransac.random_seed = int(seed)
    est.ransac.confidence = 0.9999
    est.ransac.min_inlier_ratio = 0.05
    # COLMAP's default cap (10000 trials) is what a pointmap with < 10 % inliers (e.g. an untrained network) always
    # hits: ~1 s per frame. The adaptive stop ends far earlier whenever the inlier ratio is usable (see module doc).
    est.ransac.max_num_trials = int(max_trials)
    est.ransac.min_num_trials = min(100, int(max_trials))
    return pycolmap.estimate_absolute_pose(uv, X, camera, est)


def _pycolmap_refine(res, X, uv, mask, camera, max_error_px: float) -> np.ndarray | None:
    import pycolmap

    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.loss_function_scale = float(max_error_px)
    out = pycolmap.refine_absolute_pose(res["cam_from_world"], uv, X, mask, camera, ref)
    if out is None:
        return None
    T = np.eye(4)
    T[:3, :4] = out["cam_from_world"].matrix()
    return T


def _opencv_ransac(X, uv, K, max_error_px: float, seed: int, iterations: int):
    """OpenCV RANSAC pose (rvec, tvec) or None."""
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
    return rvec, tvec


def _pose_matrix(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec).ravel()
    return T


def _reprojection_inliers(T_cw: np.ndarray, X: np.ndarray, uv: np.ndarray, K: np.ndarray, max_error_px: float):
    """(N,) bool: in front of the camera and reprojected within `max_error_px` of `uv`."""
    Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = Xc[:, 2]
    front = z > 1e-12
    proj = Xc[:, :2] / np.where(front, z, 1.0)[:, None] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
    return front & (np.linalg.norm(proj - uv, axis=1) <= max_error_px)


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
    ransac_points: int | None = 1024,
    max_trials: int = 1000,
) -> tuple[np.ndarray, np.ndarray]:
    """Robust world-to-camera pose from 2D-3D correspondences.

    Two stages: RANSAC on a random subset of `ransac_points` correspondences (pycolmap; the inlier ratio, hence
    the trial count, is the same as on all of them, while each trial's scoring is 4x cheaper), then the inliers
    among all `max_points` selected correspondences under that pose drive the non-linear refinement, so the
    accuracy is that of the larger set. Not differentiable; torch inputs are detached and moved to the CPU.

    Args:
        pts3d_world: (N, 3) world points (mm), numpy or torch.
        uv: (N, 2) pixel coordinates of those points in the image (pixel centres at integers).
        K: (3, 3) intrinsics of that image.
        conf: optional (N,) confidence; with `conf_thresh` points below it are dropped.
        conf_thresh: minimum confidence of a usable correspondence (None: keep all).
        max_error_px: RANSAC inlier threshold on the reprojection error, pixels.
        max_points: subsample uniformly to at most this many correspondences for the refinement (None: use all;
            `_select` says why not by confidence). A 320x256 pointmap has 81920 points; 4096 keeps the pose
            accuracy well under 0.1 mm.
        backend: "pycolmap" (default) or "opencv" (see the module docstring for why).
        ransac_iters: iteration count for the OpenCV backend (pycolmap stops adaptively).
        image_size: (W, H) for the pycolmap camera; default inferred from the principal point.
        seed: RANSAC / subsampling seed, for reproducible results.
        ransac_points: correspondences pycolmap's RANSAC stage sees (None: all selected ones). The OpenCV backend
            always runs its RANSAC on all of them: its fixed iteration count with a non-robust final LM loses
            accuracy on a subset (0.67 mm vs 0.12 mm at 1 px noise, 30 % outliers in tests/geometry).
        max_trials: upper bound on pycolmap's adaptive LO-RANSAC trials (1000 finds an all-inlier P3P sample with
            probability > 0.999 at 20 % inliers).

    Returns:
        T_cw: (4, 4) float64 world-to-camera transform.
        inliers: (N,) bool mask over the input correspondences: within `max_error_px` under the returned pose,
            among the selected ones (False for dropped or unused ones).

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
    if ransac_points is not None and ransac_points < 4:
        raise ValueError(f"ransac_points must be >= 4 (P3P + a check), got {ransac_points}")
    if max_trials < 1:
        raise ValueError(f"max_trials must be >= 1, got {max_trials}")
    c = None
    if conf is not None:
        c = conf.detach().cpu().numpy() if isinstance(conf, torch.Tensor) else np.asarray(conf)
        c = c.astype(np.float64).reshape(-1)
        if c.shape[0] != len(X):
            raise ValueError(f"conf must have shape ({len(X)},), got {c.shape}")
    valid = np.isfinite(X).all(1) & np.isfinite(p).all(1)
    if c is not None and conf_thresh is not None:
        valid &= c >= conf_thresh
    idx = _select(valid, max_points, seed)
    if idx.size < 4:
        raise ValueError(f"solve_pnp needs at least 4 valid correspondences, got {idx.size}")
    Xs, ps = np.ascontiguousarray(X[idx]), np.ascontiguousarray(p[idx])
    sub = np.arange(idx.size)
    if backend == "pycolmap" and ransac_points is not None and idx.size > ransac_points:
        # uniform, not by confidence: the subset must keep the spatial spread and the inlier ratio of the whole set
        sub = np.sort(np.random.default_rng(seed).choice(idx.size, size=ransac_points, replace=False))
    Xr, pr = np.ascontiguousarray(Xs[sub]), np.ascontiguousarray(ps[sub])
    T_cw = None
    if backend == "pycolmap":
        camera = _pycolmap_camera(Kn, image_size)
        res = _pycolmap_ransac(Xr, pr, camera, max_error_px, seed, max_trials)
        if res is not None:
            T0 = np.eye(4)
            T0[:3, :4] = res["cam_from_world"].matrix()
            mask = _reprojection_inliers(T0, Xs, ps, Kn, max_error_px)
            T_cw = _pycolmap_refine(res, Xs, ps, mask, camera, max_error_px) if mask.sum() >= 4 else None
    else:
        res = _opencv_ransac(Xr, pr, Kn, max_error_px, seed, ransac_iters)
        if res is not None:
            mask = _reprojection_inliers(_pose_matrix(*res), Xs, ps, Kn, max_error_px)
            if mask.sum() >= 4:
                rvec, tvec = cv2.solvePnPRefineLM(Xs[mask], ps[mask], Kn, None, *res)
                T_cw = _pose_matrix(rvec, tvec)
    if T_cw is None:
        raise ValueError(f"solve_pnp ({backend}): no pose found from {idx.size} correspondences")
    # re-score with the refined pose so the returned mask matches the returned pose
    inliers = np.zeros(len(X), dtype=bool)
    inliers[idx[_reprojection_inliers(T_cw, Xs, ps, Kn, max_error_px)]] = True
    return T_cw, inliers


@functools.lru_cache(maxsize=8)
def _pixel_grid_uv(H: int, W: int) -> np.ndarray:
    """(H*W, 2) float64 (u, v) pixel centres, row-major; cached read-only (one per stream resolution)."""
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u, v], -1).reshape(-1, 2).astype(np.float64)
    uv.setflags(write=False)
    return uv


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
    uv = _pixel_grid_uv(H, W)
    c = None
    if conf is not None:
        c = conf.detach().cpu().numpy() if isinstance(conf, torch.Tensor) else np.asarray(conf)
        c = c.reshape(-1)
    kwargs.setdefault("image_size", (W, H))
    T_cw, inl = solve_pnp(X.reshape(-1, 3), uv, K, conf=c, **kwargs)
    return T_cw, inl.reshape(H, W)
