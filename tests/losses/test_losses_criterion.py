"""Criterion: weights, per-sample supervision, all-masked batches, details, end to end on the tiny model."""

import math

import numpy as np
import pytest
import torch
from _loss_scene import PRINCIPAL_POINT, H, W, default_cameras, make_scene

from endo3r.geometry.camera import PIXEL_CENTRE
from endo3r.losses import DEFAULT_WEIGHTS, CameraFit, Criterion, conf_loss, depth_loss, flow_loss, gt_pointmaps


def _batch(scene: dict, B: int, sup: dict) -> dict:
    """A contract-shaped batch of B copies of one scene (float32), labels from the scene."""
    T = scene["pts"].shape[1]
    rep = lambda x: torch.cat([x] * B).float()  # noqa: E731
    return {
        "rgb": torch.zeros(B, T, 3, H, W),
        "K": rep(scene["K"]),
        "T_wc": rep(scene["T_wc"]),
        "depth": rep(scene["depth"]),
        "depth_valid": torch.ones(B, T, H, W, dtype=torch.bool),
        "flow_fwd": rep(scene["flow"]),
        "flow_valid": torch.cat([scene["flow_valid"]] * B),
        "depth_pseudo": rep(1.0 / scene["depth"]) ** 1.5 * 1e3,
        "depth_pseudo_valid": torch.ones(B, T, H, W, dtype=torch.bool),
        "sup": {k: torch.tensor(v) for k, v in sup.items()},
        "meta": [{} for _ in range(B)],
    }


@pytest.fixture(scope="module")
def scene():
    return make_scene(default_cameras(3), np.array([[0, 0, 0], [6.0, 3.0, 0], [12.0, 4.5, -3.0]]))


def _pred(scene, B, noise=0.5, seed=0):
    torch.manual_seed(seed)
    pts = torch.cat([scene["pts"]] * B).float()
    pts = (pts + noise * torch.randn_like(pts)).requires_grad_(True)
    conf = (1.0 + torch.rand(pts.shape[:-1])).requires_grad_(True)
    return {"pts3d_world": pts, "conf": conf}


def terms_by_hand(pred: dict, batch: dict, sup: dict):
    """((L_conf, details), (L_Dflow, details), (L_dep, details), GT validity) computed term by term, as the
    criterion should: the clips' calibration goes to both self-supervised terms (LossOptions.calibrated_K)."""
    pts, conf = pred["pts3d_world"], pred["conf"]
    gt, valid = gt_pointmaps(batch["depth"], batch["depth_valid"], batch["K"], batch["T_wc"])
    c = conf_loss(pts, conf, gt, valid, torch.tensor(sup["conf"]))
    cam = {"K": batch["K"], "principal_point": PRINCIPAL_POINT}
    f = flow_loss(pts, batch["flow_fwd"], batch["flow_valid"], torch.tensor(sup["flow"]), **cam)
    d = depth_loss(pts, batch["depth_pseudo"], batch["depth_pseudo_valid"], torch.tensor(sup["depth"]), **cam)
    return c, f, d, valid


def test_all_masked_batch_is_exact_zero_with_finite_grads(scene):
    pred = _pred(scene, 2)
    off = {"conf": [False, False], "flow": [False, False], "depth": [False, False], "metric": [False, False]}
    loss, d = Criterion(principal_point=PIXEL_CENTRE)(pred, _batch(scene, 2, off))
    assert loss.item() == 0.0 and d["loss"] == 0.0
    assert all(d[f"{t}/n"] == 0 and d[t] == 0.0 for t in ("conf", "flow", "depth"))
    loss.backward()
    for x in pred.values():
        assert x.grad is not None and torch.isfinite(x.grad).all() and (x.grad == 0).all()


def test_total_is_the_weighted_sum_of_masked_terms(scene):
    pred = _pred(scene, 3)
    sup = {
        "conf": [True, False, True],
        "flow": [False, True, True],
        "depth": [True, True, False],
        "metric": [False] * 3,
    }
    batch = _batch(scene, 3, sup)
    w = {"flow": 0.3, "depth": 2.0, "conf": 0.5}
    loss, d = Criterion(w, principal_point=PIXEL_CENTRE)(pred, batch)
    pts, conf = pred["pts3d_world"], pred["conf"]
    (lc, _), (lf, _), (ld, _), valid = terms_by_hand(pred, batch, sup)
    assert loss.item() == pytest.approx(0.3 * lf.item() + 2.0 * ld.item() + 0.5 * lc.item(), rel=1e-5)
    assert d["conf"] == pytest.approx(lc.item(), rel=1e-6) and d["conf/n"] == 2 * valid[0].sum()
    assert d["depth/n"] == 2 * 3 * H * W and d["flow/n"] > 0
    assert set(d) >= {"loss", "conf", "conf/n", "flow", "flow/n", "depth", "depth/n"}
    loss.backward()
    assert torch.isfinite(pts.grad).all() and torch.isfinite(conf.grad).all()
    # sample 1 has no conf supervision, so its confidence gets no gradient
    assert (conf.grad[1] == 0).all() and conf.grad[0].abs().sum() > 0


def test_zero_or_none_weight_skips_the_term(scene):
    pred = _pred(scene, 1)
    batch = _batch(scene, 1, {"conf": [True], "flow": [True], "depth": [True], "metric": [False]})
    # labels of a skipped term are never read
    del batch["flow_fwd"], batch["depth_pseudo"]
    loss, d = Criterion({"flow": 0, "depth": None}, principal_point=PIXEL_CENTRE)(pred, batch)
    assert "flow" not in d and "flow/n" not in d and "depth" not in d
    assert d["conf/n"] > 0 and loss.item() == pytest.approx(DEFAULT_WEIGHTS["conf"] * float(d["conf"]), rel=1e-6)


def test_bad_configuration_and_batch_are_clear_errors(scene):
    # the messages name the training config keys the criterion is built from
    with pytest.raises(ValueError, match=r"unknown loss weight\(s\) \['flw'\] \(config key loss.weights\)"):
        Criterion({"flw": 1.0}, principal_point=PIXEL_CENTRE)
    with pytest.raises(ValueError, match=r"\['alfa'\] \(config key loss.options\); valid options"):
        Criterion(alfa=0.2, principal_point=PIXEL_CENTRE)
    with pytest.raises(ValueError, match=r"loss.weights.conf must be a non-negative"):
        Criterion({"conf": -1.0}, principal_point=PIXEL_CENTRE)
    batch = _batch(scene, 1, {"conf": [True], "flow": [True], "depth": [True], "metric": [False]})
    del batch["flow_valid"]
    with pytest.raises(ValueError, match="flow_valid"):
        Criterion(principal_point=PIXEL_CENTRE)(_pred(scene, 1), batch)


def test_camera_fit_options_reach_each_term_from_a_config_mapping(scene):
    pred = _pred(scene, 1)
    batch = _batch(scene, 1, {"conf": [False], "flow": [True], "depth": [True], "metric": [False]})
    few = {"iters": 1, "plain_iters": 1}
    crit = Criterion(flow_camera=few, depth_camera={"stride": 4}, principal_point=PIXEL_CENTRE)
    assert crit.options.flow_camera == CameraFit(iters=1, plain_iters=1) and crit.options.depth_camera.stride == 4
    _, d = crit(pred, batch)
    pts, sup = pred["pts3d_world"], torch.tensor([True])
    lf, _ = flow_loss(
        pts,
        batch["flow_fwd"],
        batch["flow_valid"],
        sup,
        camera=CameraFit(**few),
        K=batch["K"],
        principal_point=PRINCIPAL_POINT,
    )
    ld, _ = depth_loss(
        pts,
        batch["depth_pseudo"],
        batch["depth_pseudo_valid"],
        sup,
        camera=CameraFit(stride=4),
        K=batch["K"],
        principal_point=PRINCIPAL_POINT,
    )
    assert d["flow"] == pytest.approx(lf.item(), rel=1e-6) and d["depth"] == pytest.approx(ld.item(), rel=1e-6)
    # one Gauss-Newton step from the identity is not the converged camera: the option really changed the fit
    default, _ = flow_loss(
        pts, batch["flow_fwd"], batch["flow_valid"], sup, K=batch["K"], principal_point=PRINCIPAL_POINT
    )
    assert lf.item() != pytest.approx(default.item(), rel=1e-4)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['iter'\] in loss option 'flow_camera'; valid keys"):
        Criterion(flow_camera={"iter": 3}, principal_point=PIXEL_CENTRE)
    with pytest.raises(ValueError, match="plain_iters <= iters"):
        Criterion(depth_camera={"iters": 2, "plain_iters": 3}, principal_point=PIXEL_CENTRE)


def test_alpha_is_settable():
    c = Criterion(alpha=0.4, principal_point=PIXEL_CENTRE)
    assert c.alpha == 0.4
    c.alpha = 0.2
    assert c.options.alpha == 0.2


def test_tiny_model_end_to_end_backward():
    """The real model's output through the criterion: finite loss and gradients reaching the heads."""
    from endo3r.model import Endo3R, ModelConfig

    torch.manual_seed(0)
    model = Endo3R(ModelConfig.tiny()).train()
    B, T, h, w = 1, 3, 32, 48
    K = torch.tensor([[[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]]])
    batch = {
        "K": K,
        "T_wc": torch.as_tensor(default_cameras(T), dtype=torch.float32)[None],
        "depth": torch.full((B, T, h, w), 80.0),
        "depth_valid": torch.ones(B, T, h, w, dtype=torch.bool),
        "flow_fwd": torch.zeros(B, T - 1, 2, h, w),
        "flow_valid": torch.ones(B, T - 1, h, w, dtype=torch.bool),
        "depth_pseudo": torch.rand(B, T, h, w),
        "depth_pseudo_valid": torch.ones(B, T, h, w, dtype=torch.bool),
        "sup": {
            "conf": torch.tensor([True]),
            "flow": torch.tensor([True]),
            "depth": torch.tensor([True]),
            "metric": torch.tensor([True]),
        },
    }
    out = model(torch.rand(B, T, 3, h, w) * 2 - 1)
    loss, d = Criterion(principal_point=PIXEL_CENTRE)(out, batch)
    assert torch.isfinite(loss) and all(np.isfinite(v) for v in d.values())
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_mixed_precision_autocast_does_not_reach_the_loss_terms(scene):
    """Lightning's bf16-mixed runs the criterion under autocast; the camera fits must still run in full precision.

    Before the fix the einsums of the Gauss-Newton fit and the projections ran in bf16 there, so the exact
    pointmaps cost ~60x more L_Dflow (0.034 px instead of 6e-4 px on this 32x24 clip).
    """
    pred = {"pts3d_world": torch.cat([scene["pts"]] * 2).float(), "conf": torch.full((2, 3, H, W), 1.5)}
    sup = {"conf": [True, True], "flow": [True, True], "depth": [True, True], "metric": [False, False]}
    batch = _batch(scene, 2, sup)
    crit = Criterion(principal_point=PIXEL_CENTRE)
    ref, d_ref = crit(pred, batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        amp, d_amp = crit(pred, batch)
    assert amp.dtype == torch.float32
    for k in ("flow", "depth", "conf"):
        assert float(d_amp[k]) == pytest.approx(float(d_ref[k]), rel=1e-4, abs=1e-7), k
    # a half-precision prediction (a head run under autocast) is promoted before the terms, not computed in bf16
    half = {k: v.to(torch.bfloat16) for k, v in pred.items()}
    loss, _ = crit(half, batch)
    assert loss.dtype == torch.float32 and torch.isfinite(loss)


def test_conf_supervises_the_target_branch_of_every_step(scene):
    """The criterion feeds pred['steps'][k].pts3d_next (frames 1..T-2) to L_conf, as Spann3R does; before, the
    target branch was supervised on the clip's last frame only and its other predictions got no gradient."""
    from endo3r.model.endo3r import StepOutput

    gt = scene["pts"].float()
    T = gt.shape[1]
    conf = torch.ones(1, T, H, W)
    nxt = (gt[:, 1] + 2.0).requires_grad_(True)  # the target branch's frame-1 guess, off by 2 mm per axis
    steps = [
        StepOutput(0, gt[:, 0], conf[:, 0], nxt, torch.ones(1, H, W)),
        StepOutput(1, gt[:, 1], conf[:, 1], gt[:, 2], conf[:, 2]),
    ]
    pred = {"pts3d_world": gt.clone(), "conf": conf, "steps": steps}
    sup = {"conf": [True], "flow": [False], "depth": [False], "metric": [False]}
    batch = _batch(scene, 1, sup)
    weights = {"flow": 0, "depth": 0}
    loss, d = Criterion(weights, principal_point=PIXEL_CENTRE)(pred, batch)
    assert d["conf/n"] == (T + 1) * H * W
    z_gt = gt.norm(dim=-1).mean()  # pred == GT: both factors equal
    assert loss.item() == pytest.approx(2.0 * math.sqrt(3) / z_gt.item() / (T + 1), rel=1e-4)
    loss.backward()
    assert nxt.grad.abs().sum() > 0
    off, d_off = Criterion(weights, conf_both_branches=False, principal_point=PIXEL_CENTRE)(pred, batch)
    assert d_off["conf/n"] == T * H * W and abs(off.item()) < 1e-6


def test_conf_supervision_without_a_calibration_names_the_clip(scene):
    """A conf-supervised clip whose K is the contract's all-zero 'none' used to give NaN GT points and a bare
    non-finite loss; now a ValueError names the clip and the missing K."""
    sup = {"conf": [False, True], "flow": [False, False], "depth": [False, False], "metric": [False, False]}
    batch = _batch(scene, 2, sup)
    batch["K"][1] = 0.0
    batch["meta"] = [
        {"dataset": "a", "sequence": "s0", "frames": [0, 1, 2]},
        {"dataset": "b", "sequence": "s1", "frames": [5, 6, 7]},
    ]
    with pytest.raises(ValueError, match=r"\('b', 's1', 5\).*K"):
        Criterion(principal_point=PIXEL_CENTRE)(_pred(scene, 2), batch)
    batch["sup"]["conf"] = torch.tensor([True, False])  # the uncalibrated clip unsupervised: fine
    loss, _ = Criterion(principal_point=PIXEL_CENTRE)(_pred(scene, 2), batch)
    assert torch.isfinite(loss)
