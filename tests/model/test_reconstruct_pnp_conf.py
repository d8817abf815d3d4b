"""The stream's pose fit hears the network's confidence: `pnp.conf_thresh` drops the points below it."""

import numpy as np
import pytest
import torch
from _gt_model import GroundTruthModel

from endo3r.reconstruct import Reconstructor

H, W, F = 48, 64, 60.0


def _pointmap(shift_x_mm: float) -> np.ndarray:
    """(H, W, 3) world points of a wavy surface seen by an unrotated camera at x = shift_x_mm, with focal F."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 50 + 4 * np.sin(u / 7) + 3 * np.cos(v / 5)
    return np.stack([(u - W / 2) / F * z + shift_x_mm, (v - H / 2) / F * z, z], -1)


def _scene() -> tuple[np.ndarray, np.ndarray]:
    """Three frames; in frames 1 and 2 the right 60% of the pixels carry points that a camera 6 mm off would see
    (a consistent wrong majority, which RANSAC alone prefers), marked with a low confidence."""
    true_x = [0.0, 1.0, 2.0]
    pts = np.stack([_pointmap(x) for x in true_x])
    conf = np.full((3, H, W), 3.0)
    wrong = np.zeros((H, W), bool)
    wrong[:, int(0.4 * W) :] = True
    for i in (1, 2):
        pts[i][wrong] = _pointmap(true_x[i] + 6.0)[wrong]
        conf[i][wrong] = 1.1
    return pts.astype(np.float32), conf.astype(np.float32)


@pytest.mark.parametrize("backend", ["pycolmap", "opencv"])
def test_conf_thresh_keeps_the_confident_points_out_of_a_wrong_majority(backend):
    torch.manual_seed(0)
    pts, conf = _scene()
    frames = [np.full((H, W, 3), 128, np.uint8)] * 3
    xs = {}
    for thresh in (None, 2.0):
        pnp = {"backend": backend} | ({} if thresh is None else {"conf_thresh": thresh})
        rec = Reconstructor(GroundTruthModel(pts, conf), policy="spann3r", pnp=pnp, flow=None, fov=False)
        out = rec.run(frames)
        rec.close()
        assert all(r.pose_ok for r in out)
        xs[thresh] = [float(r.T_wc[0, 3]) for r in out]
    # camera x relative to frame 0 (the world is frame 0's camera): 1 and 2 mm with the threshold
    np.testing.assert_allclose(np.array(xs[2.0][1:]) - xs[2.0][0], [1.0, 2.0], atol=1e-3)
    # without it the wrong majority wins: the cameras sit 6 mm off (the check above can fail)
    assert abs(xs[None][1] - xs[None][0] - 1.0) > 3.0


def test_a_conf_thresh_above_every_confidence_fails_every_pose():
    pts, conf = _scene()
    rec = Reconstructor(GroundTruthModel(pts, conf), policy="spann3r", pnp={"conf_thresh": 1e9}, flow=None, fov=False)
    out = rec.run([np.full((H, W, 3), 128, np.uint8)] * 3)
    rec.close()
    assert [r.pose_ok for r in out] == [False, False, False]
