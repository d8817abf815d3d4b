"""Optical-flow validity on a camera pan: valid_fwd is the forward-backward test on img0's grid and valid_bwd the
one on img1's grid, so the flow loss and the memory check never read uncovered pixels as correspondences."""

from __future__ import annotations

import numpy as np

from endo3r.backends.optical_flow import make_flow_backend


def test_valid_bwd_is_the_backward_test_on_img1s_grid():
    """FlowPair.valid_bwd is the forward-backward test of the backward flow on img1's grid: for a camera pan that
    moves content 12 px to the right, the pixels of img0 that leave the frame are the right-hand columns, and the
    pixels of img1 with no source in img0 are the left-hand ones. The flow loss and the memory check read both
    masks, so swapping them silently labels uncovered pixels as correspondences."""
    rng = np.random.default_rng(0)
    base = (rng.random((64, 40, 3)) * 255).astype(np.uint8)
    big = np.kron(base, np.ones((4, 4, 1), np.uint8))  # (256, 160, 3): smooth-ish blocks DIS tracks well
    big = np.ascontiguousarray(np.concatenate([big, big[:, ::-1]], axis=1))  # (256, 320, 3)
    shift = 12
    img0 = big[:, shift:]
    img1 = big[:, :-shift]  # img1(x) = img0(x - shift): content moves +shift in x
    pair = make_flow_backend("dis").pair(np.ascontiguousarray(img0), np.ascontiguousarray(img1))
    w = img0.shape[1]
    # forward: img0's last `shift` columns land beyond img1; backward: img1's first `shift` columns land before img0
    assert pair.valid_fwd[:, w - shift + 2 :].mean() < 0.1
    assert pair.valid_bwd[:, : shift - 2].mean() < 0.1
    assert pair.valid_bwd[:, w - shift + 2 :].mean() > 0.5
    assert pair.valid_fwd[:, : shift - 2].mean() > 0.5
