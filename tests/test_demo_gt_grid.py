"""The demo scores its prediction against the ground truth resized to the model's grid nearest by pixel centres
(`DEPTH_NEAREST`, as the evaluation does): plain INTER_NEAREST took the pixel (s - 1) / 2 source px up-left of the
one each predicted pixel looks at, so a prediction equal to the right GT pixels scored an error."""

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from endo3r.backends.rectify import crop_resize
from endo3r.demo import DemoConfig, _write_summary


def test_a_prediction_of_the_gt_at_the_pixels_it_looks_at_scores_no_error(tmp_path):
    rng = np.random.default_rng(0)
    frames, (H, W), (h, w) = 3, (256, 320), (64, 80)
    depth = rng.uniform(1.0, 2.0, (frames, H, W)).astype(np.float32)  # every pixel its own value
    fov_mask = rng.random((H, W)) > 0.5
    T_wc = np.repeat(np.eye(4)[None], frames, 0)
    T_wc[:, 0, 3] = np.arange(frames)
    clip = SimpleNamespace(left=np.zeros((frames, H, W, 3), np.uint8), depth=depth, T_wc=T_wc, fov_mask=fov_mask)
    exact = cv2.INTER_NEAREST_EXACT  # the pixel-centre rule, written out here rather than taken from the code
    fov = crop_resize(fov_mask.astype(np.uint8), (h, w), exact) > 0
    results = [
        SimpleNamespace(depth=crop_resize(d, (h, w), exact), T_wc=t, pose_ok=True, fov=fov)
        for d, t in zip(depth, T_wc, strict=True)
    ]
    rec = SimpleNamespace(
        policy=SimpleNamespace(num_tokens=0), model=SimpleNamespace(cfg=SimpleNamespace(to_dict=dict))
    )
    summary, _ = _write_summary(DemoConfig(frames=frames), clip, results, rec, tmp_path)
    assert summary["depth_median_scaled"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert summary["fov_iou"] == 1.0
    assert json.loads((tmp_path / "summary.json").read_text())["fov_iou"] == 1.0
