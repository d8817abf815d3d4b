"""Do L_Dflow and L_dep, alone, point toward the truth? Checked on the generator's exact ground truth.

A short clip of `endo3r.data.synthetic` (ideal rig, breathing tissue, a moving grasper; its principal point is off
the image centre like a real rectified camera) gives exact depth, T_wc, K and forward flow with occlusion and
dynamic masks. The GT pointmaps (frame-0 coordinates) are perturbed and the pointmap itself is the parameter of a
few steps of plain gradient descent on one loss term; the distance to the truth is measured up to the term's
invariances (L_Dflow: a global similarity, since every camera is refitted; L_dep: per-frame scale of depth).
"""

from __future__ import annotations

import pytest
import torch

from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.geometry import invert_T, transform_points, umeyama_sim3
from endo3r.geometry.camera import HALF_SIZE
from endo3r.losses import depth_loss, flow_loss, gt_pointmaps

H, W, T = 48, 64, 3
SUP = torch.ones(1, dtype=torch.bool)

# the estimate about (W/2, H/2), as these tests were written: the generator's principal point is some px off it,
# which test_exact_pointmaps_cost_almost_nothing_with_the_calibration shows the clip's K avoids
PRINCIPAL_POINT = HALF_SIZE


def _clip(**kw) -> dict:
    cfg = SyntheticConfig(
        num_frames=T, width=W, height=H, seed=3, rig="rectified", texture_face_px=64, vessel_trees=4, **kw
    )
    c = generate(cfg)
    depth = torch.as_tensor(c.depth)[None].double()
    K = torch.as_tensor(c.K)[None]
    T_wc = torch.as_tensor(c.T_wc)[None]
    pts, valid = gt_pointmaps(depth, depth > 0, K, T_wc)
    return {
        "pts": pts,
        "valid": valid,
        "depth": depth,
        "K": K,
        "T_wc": T_wc,
        "flow": torch.as_tensor(c.flow_fwd).permute(0, 3, 1, 2)[None].double(),
        "flow_valid": torch.as_tensor(~c.occlusion)[None] & valid[:, :-1],
        "dynamic": torch.as_tensor(c.dynamic)[None],
    }


@pytest.fixture(scope="module")
def clip() -> dict:
    return _clip()


def _flow(s: dict, pts: torch.Tensor, valid: torch.Tensor | None = None, calibrated: bool = True):
    return flow_loss(
        pts,
        s["flow"],
        s["flow_valid"] if valid is None else valid,
        SUP,
        K=s["K"] if calibrated else None,
        principal_point=PRINCIPAL_POINT,
    )


def _along_rays(s: dict, pts: torch.Tensor, t: int, gain: float) -> torch.Tensor:
    """Frame t's points moved along their GT camera rays: depth times a horizontal ramp 1 - gain .. 1 + gain."""
    out = pts.clone()
    C = s["T_wc"][0, t, :3, 3]
    ramp = 1.0 + gain * torch.linspace(-1.0, 1.0, W, dtype=pts.dtype)
    out[0, t] = C + (pts[0, t] - C) * ramp[None, :, None]
    return out


def _sim3_distance(s: dict, pts: torch.Tensor) -> float:
    """Mean distance (mm) of all valid points to the GT after the best global similarity."""
    v = s["valid"][0].reshape(-1)
    src, dst = pts[0].reshape(-1, 3)[v], s["pts"][0].reshape(-1, 3)[v]
    sc, R, t = umeyama_sim3(src, dst)
    return float((sc * src @ R.T + t - dst).norm(dim=-1).mean())


def _descend(loss_fn, pts: torch.Tensor, lr: float, steps: int) -> torch.Tensor:
    p = pts.clone().requires_grad_(True)
    for _ in range(steps):
        (g,) = torch.autograd.grad(loss_fn(p), p)
        with torch.no_grad():
            p -= lr * g
    return p.detach()


# --------------------------------------------------------------------------------------------- L_Dflow


def test_exact_pointmaps_cost_almost_nothing_with_the_calibration(clip):
    """Regression of the principal-point bug: with K estimated (principal point forced to (W/2, H/2), the
    generator's is ~2 px off) the exact pointmaps cost more than the mean flow itself; with the clip's K only
    the flow's own discretisation, tissue breathing and instrument edges remain."""
    s = clip
    mean_flow = float(s["flow"].norm(dim=2)[s["flow_valid"]].mean())
    estimated, _ = _flow(s, s["pts"], calibrated=False)
    calibrated, d = _flow(s, s["pts"])
    assert d["flow/n"] > 0.8 * (T - 1) * H * W
    assert estimated.item() > 0.5 * mean_flow
    assert calibrated.item() < 0.2 * mean_flow and calibrated.item() < 0.1


def test_flow_loss_grows_off_the_rays_but_not_along_them(clip):
    """Points pushed off their rays cost; depth changed along the last frame's rays costs nothing (L_Dflow's
    invariance: the last frame's depth never enters a camera fit), and along an inner frame's rays it only
    costs through the next camera's pose."""
    s = clip
    base = _flow(s, s["pts"])[0].item()
    off = s["pts"].clone()
    off[:, 1, :, W // 2 :, 0] += 2.0
    assert _flow(s, off)[0].item() > base + 0.3
    last = _along_rays(s, s["pts"], T - 1, 0.15)
    assert _flow(s, last)[0].item() == pytest.approx(base, abs=1e-3)  # bilinear lookup between rays only
    inner = _along_rays(s, s["pts"], 1, 0.15)
    assert abs(_flow(s, inner)[0].item() - base) < 0.05


def test_flow_descent_moves_off_ray_points_back(clip):
    """Plain gradient descent on L_Dflow alone from frame 1 shifted sideways lowers the loss and the
    similarity-aligned distance to the GT pointmaps."""
    s = clip
    start = s["pts"].clone()
    start[:, 1] += torch.tensor([1.5, -1.0, 0.0], dtype=start.dtype)
    out = _descend(lambda p: _flow(s, p)[0], start, lr=300.0, steps=12)
    assert _flow(s, out)[0].item() < 0.5 * _flow(s, start)[0].item()
    d0, d1 = _sim3_distance(s, start), _sim3_distance(s, out)
    assert d1 < 0.8 * d0, (d0, d1)


def test_dynamic_pixels_are_explained_by_the_scene_flow():
    """terms.py: pixels moving on their own cost nothing (S carries their motion) and the robust camera fit ignores
    them. The grasper's pixels move several px more than a rigid explanation allows, yet cost about what static
    pixels cost, and leaving them out of the mask hardly changes the static pixels' cost (unbiased camera)."""
    s = _clip(instrument_phase=0.3)
    dyn = s["dynamic"][:, :-1] & s["flow_valid"]
    assert dyn.sum() > 50
    full, d_full = _flow(s, s["pts"])
    static, d_static = _flow(s, s["pts"], s["flow_valid"] & ~dyn)
    n_dyn = d_full["flow/n"] - d_static["flow/n"]
    dyn_cost = (full.item() * d_full["flow/n"] - static.item() * d_static["flow/n"]) / n_dyn
    assert d_full["flow/rigid"] * d_full["flow/n"] / n_dyn > 0.5  # what the rigid motion alone leaves on them
    assert dyn_cost < 0.3 and abs(static.item() - full.item()) < 0.02


# --------------------------------------------------------------------------------------------- L_dep


def _abs_rel_median_scaled(s: dict, pts: torch.Tensor) -> float:
    """Depth AbsRel of each frame's points in its GT camera, after a per-frame median scale."""
    T_cw = invert_T(s["T_wc"][0])
    errs = []
    for t in range(T):
        z = transform_points(T_cw[t], pts[0, t])[..., 2]
        gt, v = s["depth"][0, t], s["valid"][0, t]
        z = z * (gt[v] / z[v]).median()
        errs.append(((z[v] - gt[v]).abs() / gt[v]).mean())
    return float(torch.stack(errs).mean())


def test_depth_descent_recovers_the_depth_shape(clip):
    """L_dep with the GT inverse depth (in arbitrary affine units) as label is 0 at the truth and positive at depth
    ramps along the rays of frames 1 and 2; from there plain gradient descent on its MSE part lowers the loss and
    the median-scaled depth AbsRel. (Plain descent is slow, the per-pixel gradient of a mean over ~10^4 pixels is
    ill-conditioned, and unstable with the L1-like gradient-matching part at a step that makes the MSE move.)"""
    s = clip
    label = 0.5 + 40.0 / s["depth"].clamp_min(1e-6)
    start = _along_rays(s, _along_rays(s, s["pts"], 1, 0.15), 2, -0.1)

    def loss(p, grad_weight=1.0):
        return depth_loss(
            p, label, s["valid"], SUP, K=s["K"], grad_weight=grad_weight, principal_point=PRINCIPAL_POINT
        )[0]

    assert loss(s["pts"]).item() < 1e-8 and loss(start).item() > 1e-2
    out = _descend(lambda p: loss(p, 0.0), start, lr=1e4, steps=20)
    assert loss(out, 0.0).item() < 0.7 * loss(start, 0.0).item()
    e0, e1 = _abs_rel_median_scaled(s, start), _abs_rel_median_scaled(s, out)
    assert e1 < e0 - 3e-4, (e0, e1)


def test_calibration_is_used_per_sample(clip):
    """An all-zero K (the contract's 'no calibration') falls back to the estimate; a real K is used."""
    s = clip
    est = _flow(s, s["pts"], calibrated=False)[0].item()
    zero = flow_loss(
        s["pts"],
        s["flow"],
        s["flow_valid"],
        SUP,
        K=torch.zeros(1, 3, 3, dtype=torch.float64),
        principal_point=PRINCIPAL_POINT,
    )[0]
    assert zero.item() == pytest.approx(est, rel=1e-9)
    with pytest.raises(ValueError, match="K"):
        flow_loss(s["pts"], s["flow"], s["flow_valid"], SUP, K=s["K"][0], principal_point=PRINCIPAL_POINT)
