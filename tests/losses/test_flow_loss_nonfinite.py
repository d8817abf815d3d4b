"""L_Dflow with a non-finite point in frame j: X_j is sampled bilinearly at the flow target u + O(u), so every pixel
whose target's footprint (the corners with non-zero weight) holds the point must drop out, and no other."""

import numpy as np
import pytest
import torch
from _loss_scene import PRINCIPAL_POINT, default_cameras, make_scene

from endo3r.losses import flow_loss

SUP = torch.ones(1, dtype=torch.bool)
BAD = (9, 14)  # (row, column) of the non-finite point in frame 1


def _touching(flow: np.ndarray, row: int, col: int) -> np.ndarray:
    """(H, W) bool: pixels whose bilinear sample at u + flow gives (row, col) a non-zero weight."""
    _, h, w = flow.shape
    x = np.arange(w)[None, :] + flow[0]
    y = np.arange(h)[:, None] + flow[1]
    return (np.abs(x - col) < 1) & (np.abs(y - row) < 1)


@pytest.fixture(scope="module")
def clip():
    s = make_scene(default_cameras(2))
    # off the exact geometry, so every pixel has a residual and a wrongly kept one shows in the loss
    pts = s["pts"] + 0.3 * torch.randn(s["pts"].shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    return s, pts


@pytest.mark.parametrize("coord, value", [(2, float("nan")), (0, float("inf"))])
def test_a_non_finite_point_drops_exactly_the_pixels_that_sample_it(clip, coord, value):
    s, pts = clip
    touching = torch.as_tensor(_touching(s["flow"][0, 0].numpy(), *BAD))[None, None]
    assert 2 <= int((touching & s["flow_valid"]).sum()) <= 4  # the point is inside the valid area
    bad = pts.clone()
    bad[0, 1, BAD[0], BAD[1], coord] = value
    bad.requires_grad_(True)
    loss, d = flow_loss(bad, s["flow"], s["flow_valid"], SUP, K=s["K"], principal_point=PRINCIPAL_POINT)
    # ground truth: the finite clip with those pixels' flow marked invalid (nothing else reads X_j at the point)
    ref_pts = pts.clone().requires_grad_(True)
    ref, d_ref = flow_loss(
        ref_pts, s["flow"], s["flow_valid"] & ~touching, SUP, K=s["K"], principal_point=PRINCIPAL_POINT
    )
    assert int(d["flow/n"]) == int(d_ref["flow/n"])
    assert loss.item() == pytest.approx(ref.item(), rel=1e-12, abs=0)
    (grad,) = torch.autograd.grad(loss, bad)
    (grad_ref,) = torch.autograd.grad(ref, ref_pts)
    assert torch.isfinite(grad).all() and grad[0, 1, BAD[0], BAD[1]].abs().sum() == 0
    torch.testing.assert_close(grad, grad_ref, rtol=1e-10, atol=1e-14)
