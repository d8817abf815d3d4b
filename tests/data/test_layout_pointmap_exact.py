"""The SCARED layout's scene points (X, Y from the raw, distorted pixel grid) reproject onto their own pixels to
float precision: their rays are the renderer's, undistorted to convergence."""

import cv2
import numpy as np
from _clips import make_clip

from endo3r.data.layouts import left_pointmap


def test_scene_points_reproject_onto_their_pixels():
    clip = make_clip(0)
    xyz = left_pointmap(clip, 0).astype(np.float64)
    h, w = xyz.shape[:2]
    valid = xyz[..., 2] > 0
    assert valid.mean() > 0.5
    pts = xyz[valid]
    # float32 X, Y at ~50 mm carry ~4e-6 mm of rounding: a few 1e-5 px at these focals
    pix, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), clip.stereo.K_left, clip.stereo.dist_left)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    err = np.linalg.norm(pix.reshape(-1, 2) - np.stack([u[valid], v[valid]], axis=1), axis=1)
    assert err.max() < 1e-4, err.max()
