"""Robust Gauss-Newton pose from 3D-2D correspondences, in torch: differentiable, batched, GPU-ready.

`fit_T_cw` minimises the reprojection error of world points against pixels by a fixed number of
Levenberg-Marquardt-damped Gauss-Newton steps on SE(3), unrolled so autograd differentiates it. Two users:

- the self-supervised losses (`endo3r.losses`), which need cameras that are functions of the predicted pointmaps;
- streaming inference (`endo3r.model.cameras.pose_from_pointmap(backend="gauss_newton")`), warm-started from the
  previous frame's camera: no RANSAC, no host round trip, so it runs on the GPU beside the network, where the
  pycolmap RANSAC (`endo3r.geometry.pnp`) costs 40-70 ms of one CPU core per frame at 320x256.

Why not linear DLT: with known K the DLT of [R|t] is rank deficient for planar scenes (a tissue surface is close
to planar over a frame), and projecting its 3x3 block onto SO(3) needs an SVD whose gradient blows up at repeated
singular values. Gauss-Newton minimises the very reprojection error, works on planes, and needs only 6x6 solves.
The later iterations use Geman-McClure weights (detached) so that pixels that do not move rigidly (instruments,
deforming tissue) do not drag the camera. Without RANSAC it needs a start inside the basin of convergence: the
identity for consecutive frames of a video, or the previous frame's camera.
"""

from __future__ import annotations

import torch

from endo3r.geometry.epipolar import skew

__all__ = ["fit_T_cw"]


def _geman_mcclure(res: torch.Tensor, valid: torch.Tensor, min_scale: float) -> torch.Tensor:
    """IRLS weights 1 / (1 + (r/c)^2)^2 with c = max(min_scale, 1.4826 * median |r|) per sample.

    Redescending (unlike Cauchy, whose long tail lets a large moving region still bias the camera), and the MAD
    scale keeps the weights meaningful while the residuals are all large (an untrained network).
    """
    med = torch.where(valid, res, torch.full_like(res, float("nan"))).nanmedian(dim=-1, keepdim=True).values
    c = (1.4826 * med.nan_to_num(0.0)).clamp_min(min_scale)
    return 1.0 / (1.0 + (res / c) ** 2) ** 2


def _scene_unit(P: torch.Tensor, w: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(B,) the power of two nearest the mean distance of the weighted, finite points P (B, N, 3) from the camera
    (R, t); 1 where there is none.

    A power of two makes the rescaling exact in floating point: it adds no rounding to an unrolled fit whose
    gradient, on an untrained network's pointmaps, is sensitive to it (and a factor up to sqrt(2) off the mean
    distance is immaterial to the conditioning). Falls back to all finite points when no weight is positive.
    """
    dist = (torch.einsum("bij,bnj->bni", R, P) + t[:, None, :]).norm(dim=-1)
    finite = torch.isfinite(dist)
    use = finite & (w > 0)
    use = torch.where(use.any(-1, keepdim=True), use, finite)
    n = use.sum(-1)
    mean = torch.where(use, dist, torch.zeros_like(dist)).sum(-1) / n.clamp_min(1)
    ok = (n > 0) & (mean > 0) & torch.isfinite(mean)
    return torch.exp2(torch.round(torch.log2(torch.where(ok, mean, torch.ones_like(mean)))))


def fit_T_cw(
    pts_world: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    K: torch.Tensor,
    T_init: torch.Tensor | None = None,
    n_iters: int = 12,
    n_plain: int = 3,
    robust_px: float = 0.5,
    damping: float = 1e-4,
) -> torch.Tensor:
    """World-to-camera transform minimising sum_i w_i rho(||project(T X_i) - uv_i||), unrolled Gauss-Newton.

    The update is a left perturbation exp([omega]x) applied to (R, t) plus a translation v, whose first-order
    effect on a camera point p is omega x p + v; its Jacobian through the pinhole gives each 2x6 block. The
    fit runs on the points divided by the power of two nearest their mean distance from the starting camera
    (t scaled back at the end), so the recovered camera does not depend on the scene's length unit (mm, m, or
    an arbitrary network scale): for X and k X the damping and its floor see normal matrices whose translation
    blocks differ by a factor of at most 2, instead of k^-2.

    Args:
        pts_world: (B, N, 3) world points.
        uv: (B, N, 2) observed pixels of those points.
        weights: (B, N) non-negative weights (a validity mask works); treated as constants.
        K: (B, 3, 3) intrinsics (zero skew).
        T_init: (B, 4, 4) starting world-to-camera transform, default identity. Detached: at convergence the
            solution does not depend on it, and keeping it would chain every frame's graph.
        n_iters: Gauss-Newton steps in all.
        n_plain: leading steps with plain least squares before the robust reweighting starts (a robust weight is
            only meaningful once the residuals are near their final size).
        robust_px: smallest Geman-McClure scale c in pixels (weight 1 / (1 + (r / c)^2)^2; c grows to the
            residuals' MAD scale when that is larger).
        damping: Levenberg-Marquardt factor on the diagonal of the normal matrix.

    Returns:
        (B, 4, 4) `T_cw`, dtype of `pts_world`, differentiable in `pts_world`, `uv` and `K`.
    """
    if pts_world.ndim != 3 or pts_world.shape[-1] != 3:
        raise ValueError(f"pts_world must have shape (B, N, 3), got {tuple(pts_world.shape)}")
    B, N, _ = pts_world.shape
    if uv.shape != (B, N, 2) or weights.shape != (B, N) or K.shape != (B, 3, 3):
        raise ValueError(
            f"fit_T_cw expects uv (B, N, 2), weights (B, N), K (B, 3, 3) with B={B}, N={N}; got "
            f"{tuple(uv.shape)}, {tuple(weights.shape)}, {tuple(K.shape)}"
        )
    out_dtype = pts_world.dtype
    # float64 inside: the normal matrix mixes mm^2 and pixel^2 scales
    P, q, K64 = pts_world.double(), uv.double(), K.double()
    w_data = weights.detach().double()
    if T_init is None:
        T_init = torch.eye(4, dtype=torch.float64, device=P.device).expand(B, 4, 4)
    T_init = T_init.detach().double()
    R, t = T_init[:, :3, :3], T_init[:, :3, 3]
    # Work in units of about the points' mean distance from the starting camera: the rotation columns of J scale
    # like f * |X| / z (unit-free) but the translation columns like f / z, so in large units (z ~ 1e3..1e5) the
    # translation block of H is ~1e-10 of the rotation block and the damping floor (relative to the largest
    # diagonal entry) freezes t. Rescaling the world leaves the optimum unchanged up to t -> t / unit, so the fit
    # becomes unit invariant; the unit is detached, a pure change of units (the optimum is homogeneous in P).
    unit = _scene_unit(P.detach(), w_data, R, t)
    P = P / unit[:, None, None]
    t = t / unit[:, None]
    fx, fy, cx, cy = K64[:, 0, 0, None], K64[:, 1, 1, None], K64[:, 0, 2, None], K64[:, 1, 2, None]
    # points closer than this to the camera plane are dropped from the fit (their projection is meaningless)
    z_min = 1e-6 * P.detach().norm(dim=-1).mean(-1, keepdim=True).clamp_min(1e-12)
    for it in range(n_iters):
        Xc = torch.einsum("bij,bnj->bni", R, P) + t[:, None, :]
        z = Xc[..., 2]
        front = z > z_min
        zs = torch.where(front, z, torch.ones_like(z))
        x, y = Xc[..., 0] / zs, Xc[..., 1] / zs
        r = torch.stack([fx * x + cx, fy * y + cy], -1) - q  # (B, N, 2)
        w = w_data * front.double()
        if it >= n_plain:
            w = w * _geman_mcclure(r.detach().norm(dim=-1), w > 0, robust_px)
        zero = torch.zeros_like(zs)
        J_proj = torch.stack(
            [torch.stack([fx / zs, zero, -fx * x / zs], -1), torch.stack([zero, fy / zs, -fy * y / zs], -1)], -2
        )  # (B, N, 2, 3)
        dX = torch.cat([-skew(Xc), torch.eye(3, dtype=P.dtype, device=P.device).expand(B, N, 3, 3)], -1)
        J = J_proj @ dX  # (B, N, 2, 6)
        Jw = J * w[..., None, None]
        H = torch.einsum("bnki,bnkj->bij", Jw, J)
        g = torch.einsum("bnki,bnk->bi", Jw, r)
        diag = torch.diagonal(H, dim1=-2, dim2=-1)
        # relative damping plus an absolute floor so a sample without any weight still gives a solvable system
        floor = 1e-9 * diag.detach().amax(-1, keepdim=True).clamp_min(1.0)
        H_d = H + torch.diag_embed(damping * diag + floor)
        delta = -torch.linalg.solve(H_d, g)
        omega, v = delta[:, :3], delta[:, 3:]
        dR = torch.linalg.matrix_exp(skew(omega))
        R = dR @ R
        t = torch.einsum("bij,bj->bi", dR, t) + v
    t = t * unit[:, None]
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=P.device).expand(B, 1, 4)
    return torch.cat([torch.cat([R, t[..., None]], -1), bottom], -2).to(out_dtype)
