"""SGBM disparity bias against exact ground truth (bench/sgbm_bias.py's measurements, at test size).

The renderer's GT disparity f * B / Z follows the pixel-centre convention; our SGBM path adds no offset of its own
(integer constant disparities come back exact, the clean 320x256 clip's median signed error is within 0.05 px); what
remains is OpenCV's pixel locking, signed per frac(d) and close to zero-mean over it.
"""

import dataclasses
import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from endo3r.backends.stereo_depth import SGBMParams
from endo3r.data.synthetic import SyntheticConfig, generate

BENCH = Path(__file__).resolve().parents[2] / "bench"


@pytest.fixture(scope="module")
def bench():
    cv2.setNumThreads(1)
    sys.path.insert(0, str(BENCH))  # the bench imports its sibling `_results`
    spec = importlib.util.spec_from_file_location("sgbm_bias_bench", BENCH / "sgbm_bias.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)
        sys.path.remove(str(BENCH))


@pytest.fixture(scope="module")
def small_clip():
    return generate(SyntheticConfig(num_frames=1, width=160, height=128, rig="rectified", seed=0))


def test_renderer_gt_disparity_is_pixel_centred(bench, small_clip):
    assert abs(bench.renderer_offset(small_clip)) < 0.05
    # The estimator sees an offset when there is one: a right view moved by 0.2 px more disparity.
    shifted = dataclasses.replace(small_clip, right=np.stack([bench.fourier_shift(r, 0.2) for r in small_clip.right]))
    assert bench.renderer_offset(shifted) == pytest.approx(0.2, abs=0.05)


def test_fourier_shift_moves_content_by_the_disparity(bench):
    # A horizontal cosine of period 32 px shifted by d equals the cosine evaluated at x + d.
    x = np.arange(96, dtype=np.float64)
    row = 128 + 100 * np.cos(2 * np.pi * x / 32)
    img = np.repeat(np.repeat(np.rint(row)[None, :, None], 8, axis=0), 3, axis=2).astype(np.uint8)
    out = bench.fourier_shift(img, 2.25)
    want = 128 + 100 * np.cos(2 * np.pi * (x + 2.25) / 32)
    # Interior only: the mirror seam of a non-periodic row rings near the ends.
    assert np.abs(out[4, 16:-16, 0].astype(float) - want[16:-16]).max() <= 1.0


def test_constant_disparity_pixel_locking_without_offset(bench, small_clip):
    curve = bench.constant_shift_curve(small_clip.left[0], SGBMParams(), base_px=12, steps=8)
    err = np.asarray(curve["median_error_px"])
    # Integer disparity: exact, so nothing in our path (padding, /16, the half-resolution flip check) shifts it.
    assert err[0] == 0.0
    # Pixel locking: pulled down just above an integer, up just below the next, about zero-mean over frac(d).
    assert np.all(err[1:4] < 0) and np.all(err[5:] > 0)
    assert abs(curve["mean_over_frac_px"]) < 0.05


def test_clean_clip_median_error_within_005px(bench):
    rows = [
        bench.clip_errors(generate(SyntheticConfig(num_frames=1, rig="rectified", seed=s)), SGBMParams())
        for s in (0, 1, 2)
    ]
    stats = bench.pooled(rows)
    assert abs(stats["median_px"]) <= 0.05
    assert abs(stats["median_depth_ratio"] - 1.0) <= 0.005
    assert stats["coverage"] > 0.6
    # The same measurement catches a half-pixel offset (right view moved by 0.5 px more disparity).
    clip = generate(SyntheticConfig(num_frames=1, width=160, height=128, rig="rectified", seed=0))
    moved = [(clip.left[0], bench.fourier_shift(clip.right[0], 0.5))]
    base = np.median(bench.clip_errors(clip, SGBMParams())[0])
    assert np.median(bench.clip_errors(clip, SGBMParams(), moved)[0]) - base > 0.3


def test_summarise_splits_by_fractional_disparity(bench):
    gt = np.array([10.05, 10.30, 10.55, 10.80, 11.05, 11.30, 11.55, 11.80])
    err = np.array([0.0, -0.2, 0.3, 0.1, 0.0, -0.2, 0.3, 0.1])
    s = bench.summarise(err, gt, n_gt=16)
    assert s["coverage"] == 0.5
    assert s["median_px"] == pytest.approx(0.05)
    assert s["by_frac_median_px"] == [0.0, None, -0.2, None, 0.3, None, 0.1, None]
    assert s["median_depth_ratio"] == pytest.approx(np.median(gt / (gt + err)), abs=1e-4)
