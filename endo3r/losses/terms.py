"""The three Endo3R loss terms (paper §2.3 Self-supervised Losses; L_conf §2.4), each returning (loss, details).

Every term takes the predicted global pointmaps `pts` (B, T, H, W, 3) in frame-0 coordinates, its labels, and a
(B,) per-sample supervision mask; samples outside the mask are removed before any computation, so they get an
exactly zero gradient, and a term with nothing to supervise returns an exact 0 attached to the graph. Losses are
means over all valid pixels of the supervised samples of the batch (each pixel weighs the same).

`conf_loss` (L_conf): DUSt3R/Spann3R confidence-weighted regression conf * l - alpha * log(conf), with l the
Euclidean distance between prediction and GT pointmap after each is divided by its mean distance to the origin
over the valid pixels of the whole clip (Spann3R's 'avg_dis', `fix_first=False`). Like Spann3R, both branches of
every step are supervised when the criterion passes the target branch's predictions (`extra_pts`).

`flow_loss` (L_Dflow), the paper's Eqs. for frames i -> j = i + 1:
    S(u)   = X_j(u + O(u)) - X_i(u)                      (pointmap-derived scene flow, bilinear sampling)
    f(u')  = pi(K T_{j,1} (X_i(u') + S(u'))) - u'        (pose-induced motion plus scene flow)
    L      = || f(u') - O(u') ||_1 on u' = {u : u + O(u) inside the image, flow valid}
  (also leaving out pixels where X_i(u), or a point of X_j with a non-zero bilinear weight at u + O(u), is not
  finite: non-finite points stand in as 0 and must not be blended into a sample).
  K is the sample's calibration where the batch has one (`K`), else it comes from frame 0's pointmap (Weiszfeld,
  principal point of the network's convention, `principal_point`: ((W-1)/2, (H-1)/2) for this project's networks,
  (W/2, H/2) for the public ones). The estimate's fixed principal point is a model of the camera, not the truth:
  rectified cameras have theirs some pixels away from the centre, and then even the exact pointmaps cost a large share
  of the flow itself (measured in tests/losses/test_losses_learn.py), so a known K is always preferred.
  The paper does not say how the camera T_{j,1} is estimated, and the choice decides whether the loss supervises
  anything: X_i + S equals X_j(u + O) exactly, so with a camera fitted to frame j's own pointmap on its own pixel
  grid (the inference PnP) f(u') - O(u') is only the reprojection residual of that same fit, and the pseudo-GT
  flow drops out.
  We therefore take the *pose-induced* motion literally: T_{j,1} is the rigid camera that best explains the
  flow given frame i's geometry, i.e. a robust (Geman-McClure-weighted) Gauss-Newton PnP of the correspondences
  X_i(u) <-> u + O(u) (`camera_fit.fit_T_cw`), differentiable in X_i and K. As X_i + S = X_j(u + O), the residual
  at u is the reprojection error, at its flow target, of frame j's point read there under that camera: the term
  asks frame j's pointmap to lie on the rays of the camera that frame i's geometry and the flow imply, no more.
  What it sees and what it cannot (the claims, not figures, are pinned in tests/losses/test_flow_loss_sees.py and
  test_losses_learn.py):
  - Frame j off those rays costs about f * offset / z px. Frame i enters only through the camera it fits (and K
    when that is estimated from frame 0): X_0 scaled about its camera moves camera 1's centre and costs; the whole
    clip scaled together costs nothing.
  - Depth along those rays is invisible: X_j pushed deeper along camera j's own rays (a scale jump between frames)
    costs nothing, a smooth depth ramp next to nothing, per-pixel depth factors only through the bilinear blend of
    points on different rays. An inner frame's depth counts only through the camera the next pair fits on it, the
    last frame's never. So the term does not by itself keep depth or scale continuous between frames (the paper's
    "scale continuity"): depth comes from L_dep or L_conf.
  - The pseudo-GT flow counts only through the camera fit: a pixel with a wrong flow reads X_j at the wrong target,
    and a frame j on camera j's rays projects back onto that same target, so its own residual stays ~0 (not its
    error over the pixel count). A flow error that moves the fitted camera costs: a constant offset about its size,
    i.i.d. noise less (the fewer points fitted, the noisier the camera).
  - Pixels that move on their own (instruments, deforming tissue: S carries the motion, the robust fit ignores
    them for the camera) cost nothing when frame j's points lie on camera j's rays, which is the point of the
    dynamics-aware decomposition (and, as above, whatever their depth along those rays).
  With K estimated from the pointmap (principal point fixed by the convention) the fitted camera is not the true
  one, so even a push along the true rays costs a little. Residuals are in pixels at the training
  resolution, L1 = |du| + |dv|. The chain of cameras starts at T_{0,1} = identity (the world is frame 0), and
  each fit starts from the previous one.

`depth_loss` (L_dep): the prediction's depth of frame t is z of its pointmap in its own camera (frame 0: z of
X_0; t > 0: the camera from a robust Gauss-Newton PnP of X_t on its pixel grid with K as in L_Dflow, like the
inference path but differentiable). The pseudo-label is affine-invariant *inverse* depth, so the prediction's
inverse depth gets a per-image least-squares scale and shift onto the label (the paper writes "align D to D̂";
aligning the prediction to the label instead keeps the loss in the label's units and independent of the
prediction's scale, which otherwise could shrink the loss by shrinking the scene), then MSE plus the MiDaS
gradient-matching term over 4 scales (|d/dx R| + |d/dy R| of the residual R on pairs of valid pixels,
sub-sampled by 2^k, each scale divided by its number of valid pixels). The paper prints |d/dx R + d/dy R| over the
image's pixel count M and cites MiDaS; that sum of signed gradients would cost nothing for R = x - y, a tilted
residual, so this follows MiDaS's definition (the two absolute values, valid pixels only).

Adding a term `<name>` (a term here is not selectable until `endo3r/losses/criterion.py` knows it):

1. Here: `<name>_loss(pts, <labels>, sup, ...) -> (loss, details)` on `pts` (B, T, H, W, 3) and a (B,) bool `sup`,
   following the rules above: select `pts[sup]` before computing anything, return `graph_zero(pts)` when nothing
   is supervised, average with `masked_mean`, and build `details` with `_details("<name>", value, n, ...)` (keys
   `<name>`, `<name>/n`, `<name>/<diagnostic>`: the training logs show them as `train/<name>...`). Add it to
   `__all__` (and to `endo3r/losses/__init__.py` to export it).
2. In `endo3r/losses/criterion.py`: add `"<name>"` to `TERMS` and a default weight to `DEFAULT_WEIGHTS`, and a
   branch `elif term == "<name>":` in `Criterion._total` that calls the term with the batch fields it needs
   (`_need(batch, "<field>")` names a missing one). Options of the term go into `LossOptions` (config
   `loss.options.<field>`).
3. Select it from a training config: `loss.weights.<name>=<w>` (0 or null skips it). Its per-sample mask is
   `batch["sup"]["<name>"]`; the batches' flags are only `endo3r.training.data.SUP_FLAGS` (`conf`, `flow`,
   `depth`, `metric`: `meta.json` of the shards, written by `stages/pack.py` from `pack.params.supervision`), so a
   term without a flag of its own supervises every sample (`masking.sample_mask(None, ...)`), and a new flag needs
   `pack`'s `Supervision` to write it and `SUP_FLAGS` (and the sample decoding there) to read it.
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F

from endo3r.geometry import depth_from_pointmap, depth_to_pts3d_cam, fit_scale_shift, invert_T, pixel_grid, project
from endo3r.geometry import transform_points as _transform
from endo3r.losses.camera_fit import CameraFit, estimate_K
from endo3r.losses.masking import graph_zero, masked_mean

logger = logging.getLogger(__name__)

__all__ = ["conf_loss", "depth_loss", "flow_loss", "gradient_matching", "gt_pointmaps"]


def _check_pts(pts: torch.Tensor) -> tuple[int, int, int, int]:
    if pts.ndim != 5 or pts.shape[-1] != 3:
        raise ValueError(f"pred['pts3d_world'] must have shape (B, T, H, W, 3), got {tuple(pts.shape)}")
    return tuple(pts.shape[:4])


def _check_shape(name: str, x: torch.Tensor, shape: tuple[int, ...]) -> None:
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"batch['{name}'] must have shape {tuple(shape)}, got {tuple(x.shape)}")


def _details(name: str, value: torch.Tensor, n: torch.Tensor, **extra: torch.Tensor) -> dict[str, torch.Tensor]:
    """A term's details as detached () tensors on the loss's device: `name` (its value), `name/n` (int64 valid pixel
    count) and `name/<key>` per extra diagnostic. No host read: each float() of a CUDA tensor is a stream
    synchronise, so the numbers stay on the device until a logger (or a test) reads them."""
    out = {name: value.detach().reshape(()), f"{name}/n": n.detach().to(value.device).reshape(())}
    out.update({f"{name}/{k}": v.detach().reshape(()) for k, v in extra.items()})
    return out


def _z_floor(pts: torch.Tensor) -> torch.Tensor:
    """Per-sample depth floor (B, 1, ...) relative to the scene size: a point this close to the camera plane is
    treated as behind it (its projection or inverse depth would explode)."""
    scale = pts.detach().norm(dim=-1).flatten(1).nan_to_num(0.0).mean(1).clamp_min(1e-12)
    return (1e-4 * scale).reshape((-1,) + (1,) * (pts.ndim - 2))


def _intrinsics(pts_frame0: torch.Tensor, K: torch.Tensor | None, principal_point: str) -> torch.Tensor:
    """Per-sample K (b, 3, 3): the given calibration where it is one (finite, positive focals, K[2, 2] = 1; the
    training contract fills a missing K with zeros), else `estimate_K` of frame 0's pointmap (b, H, W, 3) about
    the `principal_point` convention."""
    K_est = estimate_K(pts_frame0, principal_point=principal_point)
    if K is None:
        return K_est
    if K.shape != K_est.shape:
        raise ValueError(f"batch['K'] must have shape {tuple(K_est.shape)}, got {tuple(K.shape)}")
    K = K.to(K_est)
    ok = torch.isfinite(K).flatten(1).all(1) & (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0) & (K[:, 2, 2] == 1)
    return torch.where(ok[:, None, None], torch.nan_to_num(K, 0.0, 0.0, 0.0), K_est)


# --------------------------------------------------------------------------------------------- L_conf


def gt_pointmaps(
    depth: torch.Tensor, depth_valid: torch.Tensor, K: torch.Tensor, T_wc: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """GT pointmaps of every frame in frame-0 camera coordinates.

    Args:
        depth: (B, T, H, W) z-depth, mm (0 = invalid).
        depth_valid: (B, T, H, W) bool.
        K: (B, 3, 3) intrinsics at (H, W).
        T_wc: (B, T, 4, 4) camera-to-world.

    Returns:
        pts (B, T, H, W, 3) with invalid pixels set to 0, and valid (B, T, H, W) bool
        (depth_valid & depth > 0 & finite).
    """
    B, T, H, W = depth.shape
    _check_shape("K", K, (B, 3, 3))
    _check_shape("T_wc", T_wc, (B, T, 4, 4))
    _check_shape("depth_valid", depth_valid, (B, T, H, W))
    valid = depth_valid.bool() & torch.isfinite(depth) & (depth > 0)
    d = torch.where(valid, depth, torch.zeros_like(depth)).to(torch.float64)
    pts_cam = depth_to_pts3d_cam(d.reshape(B * T, H, W), K.to(torch.float64).repeat_interleave(T, 0))
    # frame-0 coordinates even when a dataset's world is not frame 0: T_{0<-t} = inv(T_wc[0]) T_wc[t]
    T_0t = invert_T(T_wc[:, :1].to(torch.float64)) @ T_wc.to(torch.float64)
    pts = _transform(T_0t.reshape(B * T, 4, 4), pts_cam).reshape(B, T, H, W, 3)
    pts = torch.where(valid[..., None], pts, torch.zeros_like(pts))
    return pts.to(depth.dtype), valid


def _avg_dist(pts: torch.Tensor, valid: torch.Tensor, eps: float) -> torch.Tensor:
    """Mean distance to the origin over the valid pixels of each sample's clip: (B, T, H, W, 3) -> (B,)."""
    dist = torch.where(valid, pts.norm(dim=-1), torch.zeros_like(valid, dtype=pts.dtype))
    n = valid.flatten(1).sum(1).clamp_min(1)
    return (dist.flatten(1).sum(1) / n).clamp_min(eps)


def conf_loss(
    pts: torch.Tensor,
    conf: torch.Tensor,
    gt_pts: torch.Tensor,
    valid: torch.Tensor,
    sup: torch.Tensor,
    alpha: float = 0.2,
    metric: torch.Tensor | None = None,
    metric_scale: bool = False,
    eps: float = 1e-8,
    extra_pts: torch.Tensor | None = None,
    extra_conf: torch.Tensor | None = None,
    extra_frames: list[int] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_conf: mean over valid pixels of conf * ||X/z_pred - X_gt/z_gt|| - alpha * log(conf).

    Spann3R supervises both branches of every step: the reference prediction of each frame (`pts`) and the target
    branch's provisional prediction of the next frame (`extra_*`, frames 1..T-2; the last frame's is in `pts`).
    The extra predictions are divided by the same factor z_pred (computed over `pts` only, as Spann3R does), and
    their pixels enter the same mean.

    Args:
        pts: (B, T, H, W, 3) predicted pointmaps, frame-0 coordinates.
        conf: (B, T, H, W) predicted confidence (> 0; the model's is > 1).
        gt_pts: (B, T, H, W, 3) GT pointmaps in frame-0 coordinates (`gt_pointmaps`).
        valid: (B, T, H, W) bool GT validity.
        sup: (B,) bool, samples with this supervision.
        alpha: weight of the -log(conf) regulariser (DUSt3R/Spann3R final value 0.2).
        metric: (B,) bool, samples whose GT is metric (batch['sup']['metric']); used only with `metric_scale`.
        metric_scale: when true, a metric sample's prediction is divided by the *GT* factor instead of its own,
            so its scale is supervised (the loss stays unit-free); default false = scale-invariant (Spann3R).
        eps: floor of the normalisation factors.
        extra_pts: optional (B, E, H, W, 3) further predictions (frame-0 coordinates) of the frames `extra_frames`.
        extra_conf: (B, E, H, W) their confidences (required with `extra_pts`).
        extra_frames: E clip frame indices the extra predictions are compared with.

    Returns:
        loss () and details {"conf", "conf/n", "conf/regr" (mean distance l)}.
    """
    B, T, H, W = _check_pts(pts)
    _check_shape("conf (pred)", conf, (B, T, H, W))
    _check_shape("gt pointmaps", gt_pts, (B, T, H, W, 3))
    _check_shape("depth_valid", valid, (B, T, H, W))
    n_extra = 0 if extra_pts is None else extra_pts.shape[1]
    if extra_pts is not None:
        frames = list(extra_frames or [])
        if extra_conf is None or len(frames) != n_extra or any(not 0 <= f < T for f in frames):
            raise ValueError(
                f"conf_loss: extra_pts {tuple(extra_pts.shape)} needs extra_conf and {n_extra} extra_frames in "
                f"[0, {T}), got {frames}"
            )
        _check_shape("extra pts (pred)", extra_pts, (B, n_extra, H, W, 3))
        _check_shape("extra conf (pred)", extra_conf, (B, n_extra, H, W))
    # the supervised samples' indices; their count (a shape, known once nonzero returns) says whether any is, with
    # no separate host read of sup.any()
    idx = sup.nonzero().squeeze(1)
    if idx.numel() == 0:
        z = graph_zero(pts, conf, *([] if extra_pts is None else [extra_pts, extra_conf]))
        return z, _details("conf", z, torch.zeros((), dtype=torch.long), regr=z)
    p, c, g, v = pts[idx], conf[idx], gt_pts[idx].to(pts.dtype), valid[idx].bool()
    v = v & torch.isfinite(p).all(-1) & torch.isfinite(c) & (c > 0)
    # safe values at invalid pixels keep norm / log derivatives finite there
    p = torch.where(v[..., None], p, torch.zeros_like(p))
    c = torch.where(v, c, torch.ones_like(c))
    z_gt = _avg_dist(g, v, eps)
    z_pr = _avg_dist(p, v, eps)
    if metric_scale and metric is not None:
        z_pr = torch.where(metric[idx].bool(), z_gt, z_pr)
    if n_extra:
        # the target-branch predictions join as further frames, compared with their frames' GT under the same factors
        frames = list(extra_frames)
        pe, ce = extra_pts[idx], extra_conf[idx]
        ve = valid[idx][:, frames].bool() & torch.isfinite(pe).all(-1) & torch.isfinite(ce) & (ce > 0)
        p = torch.cat([p, torch.where(ve[..., None], pe, torch.zeros_like(pe))], 1)
        c = torch.cat([c, torch.where(ve, ce, torch.ones_like(ce))], 1)
        g = torch.cat([g, g[:, frames]], 1)
        v = torch.cat([v, ve], 1)
    diff = p / z_pr[:, None, None, None, None] - g / z_gt[:, None, None, None, None]
    # sqrt of a shifted square: the plain norm has an undefined derivative where prediction == GT
    sq = (diff * diff).sum(-1)
    dist = torch.where(sq > 0, sq, torch.ones_like(sq)).sqrt() * (sq > 0)
    per_px = c * dist - alpha * torch.log(c)
    loss, n = masked_mean(per_px, v)
    regr, _ = masked_mean(dist, v)
    return loss, _details("conf", loss, n, regr=regr)


# --------------------------------------------------------------------------------------------- L_Dflow


def _sample_bilinear(pts: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of (b, H, W, C) maps at pixel positions uv (b, H, W, 2) (pixel centres at integers)."""
    _, H, W, _ = pts.shape
    grid = torch.stack([2.0 * uv[..., 0] / max(W - 1, 1) - 1.0, 2.0 * uv[..., 1] / max(H - 1, 1) - 1.0], -1)
    out = F.grid_sample(pts.permute(0, 3, 1, 2), grid.to(pts.dtype), mode="bilinear", align_corners=True)
    return out.permute(0, 2, 3, 1)


def flow_loss(
    pts: torch.Tensor,
    flow: torch.Tensor,
    flow_valid: torch.Tensor,
    sup: torch.Tensor,
    camera: CameraFit | None = None,
    K: torch.Tensor | None = None,
    *,
    principal_point: str,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_Dflow: L1 between the induced flow (pose-induced motion + scene flow) and the pseudo-GT flow.

    That is frame j's reprojection error at each flow target under the camera fitted to (X_i, flow): it keeps frame
    j's points on that camera's rays and cannot see their depth along them, nor a single pixel's flow error except
    through the fit (the module docstring has the measurements).

    Args:
        pts: (B, T, H, W, 3) predicted pointmaps, frame-0 coordinates.
        flow: (B, T-1, 2, H, W) forward optical flow i -> i+1 in pixels (batch['flow_fwd']).
        flow_valid: (B, T-1, H, W) bool.
        sup: (B,) bool, samples with flow supervision.
        camera: how each frame's camera is fitted to the pointmap (default `CameraFit()`).
        K: optional (B, 3, 3) calibration at (H, W) (batch['K']); samples without a valid one (e.g. all zeros)
            use the pointmap estimate.
        principal_point: the estimate's convention (`ModelConfig.principal_point`; `Criterion` passes its own).

    Returns:
        loss () in pixels and details {"flow", "flow/n", "flow/rigid" (L1 of the pose-induced flow alone, a
        measure of how much non-rigid motion the scene flow explains), "flow/scene_flow" (mean ||S||)}.
    """
    camera = camera if camera is not None else CameraFit()
    B, T, H, W = _check_pts(pts)
    _check_shape("flow_fwd", flow, (B, T - 1, 2, H, W))
    _check_shape("flow_valid", flow_valid, (B, T - 1, H, W))
    idx = sup.nonzero().squeeze(1)  # its count tells whether any sample is supervised (no sup.any() read)
    if T < 2 or idx.numel() == 0:
        z = graph_zero(pts)
        return z, _details("flow", z, torch.zeros((), dtype=torch.long), rigid=z, scene_flow=z)
    p_all = pts[idx]
    b = p_all.shape[0]
    finite = torch.isfinite(p_all).all(-1)
    p_all = torch.where(finite[..., None], p_all, torch.zeros_like(p_all))
    if K is not None:
        _check_shape("K", K, (B, 3, 3))
    K = _intrinsics(p_all[:, 0], None if K is None else K[idx], principal_point)
    u = pixel_grid(H, W, device=pts.device, dtype=pts.dtype).expand(b, H, W, 2)
    z_floor = _z_floor(p_all[:, 0])
    T_prev = None
    terms, rigid_terms, sf_terms, masks = [], [], [], []
    for i in range(T - 1):
        O = flow[idx, i].permute(0, 2, 3, 1).to(pts.dtype)  # (b, H, W, 2)
        m = flow_valid[idx, i].bool() & torch.isfinite(O).all(-1) & finite[:, i]
        O = torch.where(m[..., None], O, torch.zeros_like(O))
        target = u + O
        # u' of the paper: the correspondence must land inside frame j
        m = m & (target[..., 0] >= 0) & (target[..., 0] <= W - 1) & (target[..., 1] >= 0) & (target[..., 1] <= H - 1)
        X_i, X_j = p_all[:, i], p_all[:, i + 1]
        # X_j is read at the target, not at u: a pixel counts only if no corner of its bilinear footprint is a
        # non-finite point (its zero stand-in would be blended in). The indicator's sample is a sum of exact zeros
        # unless such a corner has a non-zero weight, so the test is exact.
        nonfinite = (~finite[:, i + 1]).to(pts.dtype)[..., None]
        X_t, nonfinite_t = _sample_bilinear(torch.cat([X_j, nonfinite], -1), target).split([3, 1], -1)
        m = m & (nonfinite_t[..., 0] == 0)
        S = X_t - X_i
        k = camera.stride
        T_j = camera(
            X_i[:, ::k, ::k].reshape(b, -1, 3),
            target[:, ::k, ::k].reshape(b, -1, 2),
            m[:, ::k, ::k].reshape(b, -1).to(pts.dtype),
            K,
            T_init=T_prev,
        )
        T_prev = T_j
        moved = _transform(T_j, X_i + S)
        rigid = _transform(T_j, X_i)
        ok = m & (moved[..., 2] > z_floor) & (rigid[..., 2] > z_floor)
        one = torch.ones_like(moved[..., 2:])
        moved = torch.where(ok[..., None], moved, torch.cat([torch.zeros_like(moved[..., :2]), one], -1))
        rigid = torch.where(ok[..., None], rigid, torch.cat([torch.zeros_like(rigid[..., :2]), one], -1))
        f_hat = project(moved, K, n_point_dims=2) - u
        f_rigid = project(rigid, K, n_point_dims=2) - u
        terms.append((f_hat - O).abs().sum(-1))
        rigid_terms.append((f_rigid - O).abs().sum(-1).detach())
        sf_terms.append(S.detach().norm(dim=-1))
        masks.append(ok)
    mask = torch.stack(masks, 1)
    loss, n = masked_mean(torch.stack(terms, 1), mask)
    # exact zeros on every prediction's graph, needed when no pixel is valid; added always, so nothing asks the
    # device whether n == 0 (adding 0 changes neither the value nor the gradient)
    loss = loss + graph_zero(pts)
    rigid_l, _ = masked_mean(torch.stack(rigid_terms, 1), mask)
    sf, _ = masked_mean(torch.stack(sf_terms, 1), mask)
    return loss, _details("flow", loss, n, rigid=rigid_l, scene_flow=sf)


# --------------------------------------------------------------------------------------------- L_dep


def gradient_matching(residual: torch.Tensor, mask: torch.Tensor, scales: int = 4) -> torch.Tensor:
    """MiDaS multi-scale gradient-matching term of a residual map.

    At scale k (k = 0..scales-1) the residual and mask are sub-sampled by 2^k (every 2^k-th pixel); the term is
    sum over pairs of horizontally / vertically adjacent valid pixels of |dR|, divided by that scale's number of
    valid pixels, summed over the scales.

    Args:
        residual: (N, H, W) aligned prediction minus target.
        mask: (N, H, W) bool validity.
        scales: number of scales (MiDaS and the paper: 4).

    Returns:
        () tensor; exactly 0 when nothing is valid.
    """
    if residual.shape != mask.shape or residual.ndim != 3:
        raise ValueError(f"residual and mask must both be (N, H, W), got {tuple(residual.shape)}, {tuple(mask.shape)}")
    r = torch.where(mask, residual, torch.zeros_like(residual))
    total = residual.new_zeros(())
    for k in range(scales):
        step = 2**k
        rk, mk = r[:, ::step, ::step], mask[:, ::step, ::step]
        mx = mk[:, :, 1:] & mk[:, :, :-1]
        my = mk[:, 1:, :] & mk[:, :-1, :]
        gx = torch.where(mx, (rk[:, :, 1:] - rk[:, :, :-1]).abs(), torch.zeros_like(rk[:, :, 1:]))
        gy = torch.where(my, (rk[:, 1:, :] - rk[:, :-1, :]).abs(), torch.zeros_like(rk[:, 1:, :]))
        total = total + (gx.sum() + gy.sum()) / mk.sum().clamp_min(1).to(r.dtype)
    return total


def predicted_depth(
    pts: torch.Tensor,
    camera: CameraFit | None = None,
    K: torch.Tensor | None = None,
    *,
    principal_point: str,
) -> torch.Tensor:
    """z-depth of each frame's pointmap in its own estimated camera, differentiable.

    Args:
        pts: (B, T, H, W, 3) predicted pointmaps in frame-0 coordinates (finite).
        camera: how each frame's camera (t > 0) is fitted (default `CameraFit()`).
        K: optional (B, 3, 3) calibration at (H, W); samples without a valid one use the pointmap estimate.
        principal_point: the estimate's convention (`ModelConfig.principal_point`).

    Returns:
        (B, T, H, W) depth; frame 0 is z of its pointmap.
    """
    camera = camera if camera is not None else CameraFit()
    B, T, H, W = _check_pts(pts)
    K = _intrinsics(pts[:, 0], K, principal_point)
    k = camera.stride
    uv = pixel_grid(H, W, device=pts.device, dtype=pts.dtype)[::k, ::k].reshape(1, -1, 2)
    uv = uv.expand(B, uv.shape[1], 2)
    ones = pts.new_ones(B, uv.shape[1])
    depths = [pts[:, 0, ..., 2]]
    T_prev = None
    for t in range(1, T):
        T_cw = camera(pts[:, t, ::k, ::k].reshape(B, -1, 3), uv, ones, K, T_init=T_prev)
        T_prev = T_cw
        depths.append(depth_from_pointmap(pts[:, t], T_cw))
    return torch.stack(depths, 1)


def depth_loss(
    pts: torch.Tensor,
    label: torch.Tensor,
    label_valid: torch.Tensor,
    sup: torch.Tensor,
    grad_weight: float = 1.0,
    scales: int = 4,
    camera: CameraFit | None = None,
    K: torch.Tensor | None = None,
    *,
    principal_point: str,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_dep: scale-and-shift-aligned inverse-depth MSE plus multi-scale gradient matching.

    Frame t > 0's depth comes from its fitted camera, so it needs pointmaps good enough for that fit: from random
    weights the fit puts a frame's points behind its camera, no pixel is valid and only frame 0 is supervised (the
    GT-free recipes start from trained weights; `configs/train/demo.yaml` trains from scratch on L_conf alone).

    Args:
        pts: (B, T, H, W, 3) predicted pointmaps, frame-0 coordinates.
        label: (B, T, H, W) affine-invariant inverse-depth pseudo-label (batch['depth_pseudo']).
        label_valid: (B, T, H, W) bool.
        sup: (B,) bool, samples with depth supervision.
        grad_weight: weight of the gradient-matching term (the paper adds it with weight 1).
        scales: gradient-matching scales.
        camera: how each frame's camera (t > 0) is fitted (default `CameraFit()`).
        K: optional (B, 3, 3) calibration at (H, W) (batch['K']); samples without a valid one use the estimate.
        principal_point: the estimate's convention (`ModelConfig.principal_point`; `Criterion` passes its own).

    Returns:
        loss () and details {"depth", "depth/n", "depth/mse", "depth/grad"}.
    """
    B, T, H, W = _check_pts(pts)
    _check_shape("depth_pseudo", label, (B, T, H, W))
    _check_shape("depth_pseudo_valid", label_valid, (B, T, H, W))
    if K is not None:
        _check_shape("K", K, (B, 3, 3))
    idx = sup.nonzero().squeeze(1)  # its count tells whether any sample is supervised (no sup.any() read)
    if idx.numel() == 0:
        z = graph_zero(pts)
        return z, _details("depth", z, torch.zeros((), dtype=torch.long), mse=z, grad=z)
    p, lab = pts[idx], label[idx].to(pts.dtype)
    finite = torch.isfinite(p).all(-1)
    p = torch.where(finite[..., None], p, torch.zeros_like(p))
    z = predicted_depth(p, camera, None if K is None else K[idx], principal_point=principal_point)
    v = label_valid[idx].bool() & torch.isfinite(lab) & finite & (z > _z_floor(p))
    inv = 1.0 / torch.where(v, z, torch.ones_like(z))
    lab = torch.where(v, lab, torch.zeros_like(lab))
    b = p.shape[0]
    # float64: the normal equations of the scale-shift fit cancel catastrophically in float32 (inverse depths
    # with a small spread around a large mean)
    inv_f, lab_f, v_f = inv.reshape(b * T, -1).double(), lab.reshape(b * T, -1).double(), v.reshape(b * T, -1)
    s, sh = fit_scale_shift(inv_f, lab_f, weights=v_f.double())
    aligned = s[:, None] * inv_f + sh[:, None]
    res = (aligned - lab_f).reshape(b * T, H, W)
    vm = v.reshape(b * T, H, W)
    mse, n = masked_mean(res * res, vm)
    grad = gradient_matching(res, vm, scales)
    loss = (mse + grad_weight * grad).to(pts.dtype)
    loss = loss + graph_zero(pts)  # always, as in flow_loss: no host read of n == 0
    return loss, _details("depth", loss, n, mse=mse, grad=grad)
