"""L_conf: GT pointmaps from depth/K/T_wc, scale invariance, a hand-computed value, per-sample masking."""

import math

import numpy as np
import pytest
import torch
from _loss_scene import default_cameras, make_scene

from endo3r.losses import conf_loss, gt_pointmaps


@pytest.fixture(scope="module")
def scene():
    return make_scene(default_cameras(3))


def test_gt_pointmaps_match_raycast(scene):
    s = scene
    valid = torch.ones_like(s["depth"], dtype=torch.bool)
    pts, v = gt_pointmaps(s["depth"], valid, s["K"], s["T_wc"])
    assert v.all()
    assert torch.allclose(pts, s["pts"], atol=1e-9)


def test_gt_pointmaps_are_relative_to_frame0_and_mask_invalid(scene):
    """A world that is not frame 0 (all T_wc premultiplied by one transform) gives the same frame-0 pointmaps."""
    s = scene
    A = torch.as_tensor(np.array([[0.0, -1, 0, 10], [1, 0, 0, -5], [0, 0, 1, 3], [0, 0, 0, 1]]))
    depth = s["depth"].clone()
    depth[0, 1, 0, 0] = 0.0
    valid = torch.ones_like(depth, dtype=torch.bool)
    valid[0, 2, 3, 4] = False
    pts, v = gt_pointmaps(depth, valid, s["K"], A @ s["T_wc"])
    assert not v[0, 1, 0, 0] and not v[0, 2, 3, 4] and v.sum() == v.numel() - 2
    assert torch.allclose(pts[v], s["pts"][v], atol=1e-9)
    assert (pts[~v] == 0).all()


def test_prediction_equal_to_gt_up_to_scale_is_zero(scene):
    s = scene
    gt = s["pts"].float()
    valid = torch.ones(gt.shape[:-1], dtype=torch.bool)
    pred = (3.7 * gt).requires_grad_(True)
    conf = torch.ones(gt.shape[:-1])
    loss, d = conf_loss(pred, conf, gt, valid, torch.tensor([True]))
    assert abs(loss.item()) < 1e-6 and d["conf/n"] == valid.sum()
    loss.backward()
    assert torch.isfinite(pred.grad).all()


def test_hand_computed_value():
    """Two points at unit distance (both factors 1): l = (sqrt(2), 0), conf = (2, 3)."""
    gt = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]]).reshape(1, 1, 1, 2, 3)
    pred = torch.tensor([[0.0, 0, 1.0], [0, 1.0, 0]]).reshape(1, 1, 1, 2, 3)
    conf = torch.tensor([2.0, 3.0]).reshape(1, 1, 1, 2)
    valid = torch.ones(1, 1, 1, 2, dtype=torch.bool)
    alpha = 0.3
    loss, d = conf_loss(pred, conf, gt, valid, torch.tensor([True]), alpha=alpha)
    expected = (2 * math.sqrt(2) - alpha * math.log(2) + 0 - alpha * math.log(3)) / 2
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    assert d["conf/regr"] == pytest.approx(math.sqrt(2) / 2, rel=1e-6)


def test_normalisation_and_metric_scale():
    """Pred = 2 x GT: zero when each is normalised by its own factor; with metric_scale on a metric sample the
    prediction is divided by the GT factor, so l = ||2p - p|| / z_gt = ||p|| / z_gt (mean 1 with conf = 1)."""
    gt = torch.tensor([[3.0, 0, 0], [0, 0, 1.0]]).reshape(1, 1, 1, 2, 3)  # factor 2
    valid = torch.ones(1, 1, 1, 2, dtype=torch.bool)
    conf = torch.ones(1, 1, 1, 2)
    sup = torch.tensor([True])
    loss, _ = conf_loss(2 * gt, conf, gt, valid, sup, metric=torch.tensor([True]))
    assert abs(loss.item()) < 1e-7
    loss, d = conf_loss(2 * gt, conf, gt, valid, sup, metric=torch.tensor([True]), metric_scale=True)
    assert loss.item() == pytest.approx((3.0 / 2 + 1.0 / 2) / 2, rel=1e-6)
    loss, _ = conf_loss(2 * gt, conf, gt, valid, sup, metric=torch.tensor([False]), metric_scale=True)
    assert abs(loss.item()) < 1e-7


def test_unsupervised_sample_contributes_no_gradient(scene):
    s = scene
    gt = torch.cat([s["pts"], s["pts"]]).float()
    valid = torch.ones(gt.shape[:-1], dtype=torch.bool)
    pred = (gt + torch.randn_like(gt)).requires_grad_(True)
    conf = (1.5 * torch.ones(gt.shape[:-1])).requires_grad_(True)
    loss, d = conf_loss(pred, conf, gt, valid, torch.tensor([True, False]))
    loss.backward()
    assert d["conf/n"] == valid[0].sum()
    assert (pred.grad[1] == 0).all() and (conf.grad[1] == 0).all()
    assert pred.grad[0].abs().sum() > 0 and conf.grad[0].abs().sum() > 0


def test_invalid_pixels_ignored_even_if_nan(scene):
    s = scene
    gt = s["pts"].float()
    valid = torch.ones(gt.shape[:-1], dtype=torch.bool)
    valid[0, 0, :4] = False
    pred = (2 * gt).clone()
    pred[0, 0, :4] = float("nan")
    pred.requires_grad_(True)
    loss, _ = conf_loss(pred, torch.ones(gt.shape[:-1]), gt, valid, torch.tensor([True]))
    assert abs(loss.item()) < 1e-6
    loss.backward()
    assert torch.isfinite(pred.grad).all()
    loss, d = conf_loss(pred, torch.ones(gt.shape[:-1]), gt, torch.zeros_like(valid), torch.tensor([True]))
    assert loss.item() == 0.0 and d["conf/n"] == 0


def test_target_branch_predictions_join_under_the_reference_factor():
    """Spann3R supervises both branches: an extra (target-branch) prediction of frame 1 is compared with frame 1's GT,
    divided by the factor of the main predictions (1 here), not by its own.

    GT = pred = the unit axes (both factors 1, conf 1: zero cost); the extra prediction (10, 0, 0) with conf 2
    costs 2 * ||(10, 0, 0) - (0, 1, 0)|| - alpha * log 2 = 2 sqrt(101) - alpha log 2, averaged over 4 pixels.
    """
    gt = torch.eye(3).reshape(1, 3, 1, 1, 3)
    valid = torch.ones(1, 3, 1, 1, dtype=torch.bool)
    conf = torch.ones(1, 3, 1, 1)
    extra = torch.tensor([10.0, 0, 0]).reshape(1, 1, 1, 1, 3).requires_grad_(True)
    extra_conf = torch.full((1, 1, 1, 1), 2.0)
    alpha = 0.2
    loss, d = conf_loss(
        gt.clone(), conf, gt, valid, torch.tensor([True]), alpha=alpha,
        extra_pts=extra, extra_conf=extra_conf, extra_frames=[1],
    )  # fmt: skip
    assert d["conf/n"] == 4
    assert loss.item() == pytest.approx((2 * math.sqrt(101) - alpha * math.log(2)) / 4, rel=1e-6)
    loss.backward()
    assert extra.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="extra_frames"):
        conf_loss(gt, conf, gt, valid, torch.tensor([True]), extra_pts=extra, extra_conf=extra_conf, extra_frames=[3])
