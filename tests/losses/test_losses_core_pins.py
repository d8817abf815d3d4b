"""Pins of loss behaviour the other loss tests leave open because their clips are all valid (or all invalid): the
normalisation and the scale-shift fit use the valid pixels only, and gradient matching needs both pixels of a pair."""

import math

import torch
from _loss_scene import PRINCIPAL_POINT, default_cameras, make_scene

from endo3r.losses import conf_loss, depth_loss, gradient_matching

SUP = torch.tensor([True])


def test_conf_loss_normalises_by_the_mean_distance_over_valid_pixels_only():
    """2 of 6 pixels valid, hand-computed: GT z = 2, 4 (mean distance 3) -> 2/3, 4/3; prediction z = 6, 6 (mean 6)
    -> 1, 1; distance 1/3 at each, so L = c / 3 - alpha log c. Dividing the sums by all 6 pixels would give 1."""
    gt = torch.full((1, 1, 2, 3, 3), 50.0, dtype=torch.float64)  # invalid pixels: anything
    pred = torch.full((1, 1, 2, 3, 3), -9.0, dtype=torch.float64)
    gt[0, 0, 0, 0], gt[0, 0, 0, 1] = torch.tensor([0.0, 0.0, 2.0]), torch.tensor([0.0, 0.0, 4.0])
    pred[0, 0, 0, :2] = torch.tensor([0.0, 0.0, 6.0])
    valid = torch.zeros(1, 1, 2, 3, dtype=torch.bool)
    valid[0, 0, 0, :2] = True
    conf = torch.full((1, 1, 2, 3), 0.3, dtype=torch.float64)
    conf[valid] = 2.0
    loss, det = conf_loss(pred, conf, gt, valid, SUP, alpha=0.2)
    assert math.isclose(float(det["conf/regr"]), 1.0 / 3.0, rel_tol=1e-12)
    assert math.isclose(float(loss), 2.0 / 3.0 - 0.2 * math.log(2.0), rel_tol=1e-12)
    assert int(det["conf/n"]) == 2


def test_depth_loss_fits_scale_and_shift_on_the_valid_pixels_only():
    """An exact affine inverse-depth label on the valid half and garbage on the invalid half: the loss is 0."""
    s = make_scene(default_cameras(2))
    label = 0.37 / s["depth"] + 0.05
    valid = torch.ones_like(label, dtype=torch.bool)
    half = label.shape[-1] // 2
    valid[..., half:] = False
    label[..., half:] = 123.0
    loss, det = depth_loss(s["pts"], label, valid, SUP, K=s["K"], principal_point=PRINCIPAL_POINT)
    assert int(det["depth/n"]) == int(valid.sum())
    assert float(loss) < 1e-12


def test_gradient_matching_drops_every_pair_touching_an_invalid_pixel():
    """Ramp a u + b v with one invalid pixel inside: of the H (W-1) horizontal pairs 2 touch it, of the (H-1) W
    vertical pairs 2 do; every other pair contributes |a| or |b|, over H W - 1 valid pixels."""
    Hh, Ww, a, b = 5, 6, 2.0, 3.0
    v, u = torch.meshgrid(torch.arange(Hh, dtype=torch.float64), torch.arange(Ww, dtype=torch.float64), indexing="ij")
    mask = torch.ones(1, Hh, Ww, dtype=torch.bool)
    mask[0, 2, 3] = False
    expected = (a * (Hh * (Ww - 1) - 2) + b * ((Hh - 1) * Ww - 2)) / (Hh * Ww - 1)
    got = gradient_matching((a * u + b * v)[None], mask, scales=1)
    assert math.isclose(float(got), expected, rel_tol=1e-12)
