"""Camera realism of the synthetic generator: defaults unchanged, and each effect does what its model says."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from endo3r.data._render_sensor import jpeg_roundtrip, sensor_noise, vignetting_gain
from endo3r.data.synthetic import SyntheticConfig, generate

TINY = SyntheticConfig(num_frames=4, width=96, height=80, fps=10.0, texture_face_px=64, vessel_trees=8, seed=3)
# Pixel statistics of generate(TINY), computed with the generator as it was before the realism effects existed
# (sums over all frames and pixels, per RGB channel, and the sum of squares of the left view).
TINY_LEFT_SUM = (3535517, 2655722, 2546666)
TINY_RIGHT_SUM = (3598455, 2666017, 2555989)
TINY_LEFT_SQ = 898083611
# Allowed drift of a sum (DN over the whole clip): room for a last-bit float difference on another CPU flipping the
# rounding of a few pixels, far below what any effect at any non-zero setting changes (checked below).
SUM_TOL = 64

REALISM_FIELDS = {
    "noise_photons": 0.0,
    "read_noise_dn": 0.0,
    "motion_blur_exposure_s": 0.0,
    "motion_blur_samples": 5,
    "specular_wet": 0.0,
    "specular_wet_shininess": 200.0,
    "specular_wet_slope": 0.45,
    "vignetting": 0.0,
    "jpeg_quality": 0,
    "fov_radius": 0.0,
    "fov_rim_px": 2.0,
}


def _stats_drift(clip) -> int:
    left = clip.left.reshape(-1, 3).astype(np.int64)
    right = clip.right.reshape(-1, 3).astype(np.int64)
    drift = np.abs(left.sum(0) - TINY_LEFT_SUM).max()
    drift = max(drift, np.abs(right.sum(0) - TINY_RIGHT_SUM).max())
    return int(max(drift, abs(int((left**2).sum()) - TINY_LEFT_SQ) // 255))


@pytest.fixture(scope="module")
def tiny_clean():
    return generate(TINY)


def _linear(img: np.ndarray) -> np.ndarray:
    """Inverse of the generator's tone curve (uint8 -> linear radiance)."""
    return (img.astype(np.float64) / 255.0) ** 2.2


def test_defaults_match_the_generator_before_the_effects(tiny_clean):
    assert {f.name: f.default for f in dataclasses.fields(SyntheticConfig) if f.name in REALISM_FIELDS} == (
        REALISM_FIELDS
    )
    explicit = generate(dataclasses.replace(TINY, **REALISM_FIELDS))
    assert explicit.fov_mask is None and tiny_clean.fov_mask is None  # no image circle: every pixel sees
    for key in ("left", "right", "depth", "flow_fwd", "occlusion", "dynamic", "T_wc"):
        np.testing.assert_array_equal(getattr(explicit, key), getattr(tiny_clean, key), err_msg=key)
    assert _stats_drift(tiny_clean) <= SUM_TOL


@pytest.mark.parametrize(
    "effect",
    [
        {"noise_photons": 5000.0},
        {"read_noise_dn": 0.5},
        {"motion_blur_exposure_s": 0.02},
        {"specular_wet": 3.0},
        {"vignetting": 0.05},
        {"jpeg_quality": 95},
        {"fov_radius": 0.9},
    ],
)
def test_each_effect_changes_images_only(tiny_clean, effect):
    cfg = dataclasses.replace(TINY, **effect)
    clip = generate(cfg)
    # Even mild settings move the statistics well past the tolerance of the defaults check, so that check can fail.
    assert _stats_drift(clip) > 4 * SUM_TOL, effect
    for key in ("depth", "flow_fwd", "occlusion", "dynamic", "T_wc", "timestamps", "K"):
        np.testing.assert_array_equal(getattr(clip, key), getattr(tiny_clean, key), err_msg=f"{effect}: {key}")
    # Deterministic given the seed.
    again = generate(cfg)
    np.testing.assert_array_equal(again.left, clip.left)
    np.testing.assert_array_equal(again.right, clip.right)


def test_sensor_noise_variance_is_poisson_gaussian():
    rng = np.random.default_rng(0)
    photons, read = 800.0, 2.0
    for level in (0.0, 0.02, 0.1, 0.3, 0.6, 0.9, 1.4):
        x = np.full(40000, level, np.float32)
        dn = 255.0 * sensor_noise(x, photons, read, rng)
        r = min(level, 1.0)  # the well saturates at full exposure
        predicted = 255.0**2 * r / photons + read**2
        assert abs(dn.mean() - 255.0 * r) < 0.1 + 4 * np.sqrt(predicted / x.size)
        # The variance of a 40000-sample variance estimate is within ~1 %; 4 % is several standard errors.
        assert dn.var() == pytest.approx(predicted, rel=0.04), level
    np.testing.assert_array_equal(sensor_noise(np.full(8, 0.3, np.float32), 0.0, 0.0, rng), np.float32(0.3))


def test_clip_noise_follows_the_model_after_the_tone_curve():
    clean = generate(dataclasses.replace(TINY, num_frames=2))
    photons, read = 3000.0, 1.5
    noisy = generate(dataclasses.replace(TINY, num_frames=2, noise_photons=photons, read_noise_dn=read))
    r = _linear(clean.left)
    diff = 255.0 * (_linear(noisy.left) - r)
    ratios, variances = [], []
    for lo, hi in ((0.05, 0.12), (0.12, 0.25), (0.25, 0.6)):
        m = (r >= lo) & (r < hi)
        assert m.sum() > 500
        predicted = np.mean(255.0**2 * r[m] / photons) + read**2
        ratios.append(diff[m].var() / predicted)
        variances.append(diff[m].var())
    print("measured / Poisson-Gaussian variance per brightness bin:", np.round(ratios, 3))
    # The 8-bit rounding of both images adds a little (the 1.15 margin); shot noise makes brighter pixels noisier.
    assert all(0.85 < q < 1.15 for q in ratios)
    assert variances[0] < variances[1] < variances[2]
    assert not np.array_equal(noisy.left, noisy.right)  # independent noise per view


def test_vignetting_falls_off_radially():
    v = 0.5
    cfg = dataclasses.replace(TINY, num_frames=1, light_power=400.0)  # darker: no saturated pixel to clip
    clean, vig = generate(cfg), generate(dataclasses.replace(cfg, vignetting=v))
    K = clean.K
    gain = vignetting_gain(K, cfg.width, cfg.height, v).reshape(cfg.height, cfg.width)
    u, w = np.meshgrid(np.arange(cfg.width), np.arange(cfg.height))
    rho2 = ((u - K[0, 2]) ** 2 + (w - K[1, 2]) ** 2) / max(
        (x - K[0, 2]) ** 2 + (y - K[1, 2]) ** 2 for x in (0, cfg.width - 1) for y in (0, cfg.height - 1)
    )
    np.testing.assert_allclose(gain, 1.0 - v * rho2, atol=1e-6)
    r0, r1 = _linear(clean.left[0]).mean(-1), _linear(vig.left[0]).mean(-1)
    ok = (clean.left[0].max(-1) < 250) & (r0 > 0.03)
    ratio = r1[ok] / r0[ok]
    err = np.abs(ratio - (1.0 - v * rho2[ok]))
    print(f"vignetting: |measured - predicted| median {np.median(err):.4f}, p95 {np.percentile(err, 95):.4f}")
    assert np.median(err) < 0.02 and np.percentile(err, 95) < 0.06
    # Radial: mean ratio in rings of growing radius falls monotonically from ~1 to ~1 - v.
    rings = [ratio[(rho2[ok] >= a) & (rho2[ok] < a + 0.2)].mean() for a in (0.0, 0.2, 0.4, 0.6, 0.8)]
    assert all(a > b for a, b in zip(rings, rings[1:])) and rings[0] > 0.9 and rings[-1] < 1 - 0.75 * v


def _energy_along_and_across(img: np.ndarray, flow: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    g = img.astype(np.float64).mean(-1)
    # High frequencies only: the smooth light fall-off has a large gradient that no blur changes.
    g = g - cv2.GaussianBlur(g, (0, 0), 3.0)
    gx = cv2.Sobel(g, cv2.CV_64F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_64F, 0, 1, ksize=3)
    d = flow / np.maximum(np.linalg.norm(flow, axis=-1, keepdims=True), 1e-9)
    along = gx * d[..., 0] + gy * d[..., 1]
    across = -gx * d[..., 1] + gy * d[..., 0]
    return float(np.mean(along[mask] ** 2)), float(np.mean(across[mask] ** 2))


def test_motion_blur_removes_detail_along_the_motion_only():
    # Frame 1 (t = 0.2 s): the camera starts at rest at t = 0, so frame 0 barely blurs; by t = 0.2 s it moves fast.
    cfg = SyntheticConfig(
        num_frames=3, width=128, height=96, fps=5.0, speed_mm_s=40.0, texture_face_px=128, vessel_trees=30, seed=1
    )
    clean = generate(cfg)
    blur = generate(dataclasses.replace(cfg, motion_blur_exposure_s=0.2, motion_blur_samples=9))
    # Blur length ~ |flow| per frame (shutter = one frame time); judge where the motion spans several pixels.
    flow = clean.flow_fwd[1]
    mag = np.linalg.norm(flow, axis=-1)
    mask = (mag > 4.0) & ~clean.dynamic[1] & ~clean.occlusion[1]
    assert mask.sum() > 500, mask.sum()
    a0, c0 = _energy_along_and_across(clean.left[1], flow, mask)
    a1, c1 = _energy_along_and_across(blur.left[1], flow, mask)
    print(f"blur keeps {a1 / a0:.3f} of the gradient energy along the motion, {c1 / c0:.3f} across it")
    # Measured (seed 1): 0.24 along vs 0.57 across (across drops too: the path curves and zooms within the shutter).
    assert a1 / a0 < 0.6 * (c1 / c0)
    assert a1 / a0 < 0.4
    # The blurred frame is the shutter-average of the scene around the frame instant: no net shift of the image.
    assert np.abs(blur.left[1].astype(float) - clean.left[1]).mean() < 6.0


def _warp(img: np.ndarray, map_xy: np.ndarray) -> np.ndarray:
    m = map_xy.astype(np.float32)
    return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_wet_highlights_are_spots_that_move_and_differ_between_views():
    # Rectified rig, no instrument: the right view maps to the left by the disparity f B / depth (exact GT).
    cfg = SyntheticConfig(
        num_frames=2, width=160, height=128, fps=2.0, texture_face_px=128, vessel_trees=30, seed=4,
        rig="rectified", instrument=False,
    )  # fmt: skip
    dry = generate(cfg)
    wet = generate(dataclasses.replace(cfg, specular_wet=3.0))
    H, W = cfg.height, cfg.width
    glint = [(wet.left[t].astype(int) - dry.left[t]).min(-1) > 40 for t in range(2)]
    glint_r = (wet.right[0].astype(int) - dry.right[0]).min(-1) > 40
    assert np.all(wet.left.astype(int) >= dry.left)  # the film only adds (white) light
    frac = glint[0].mean()
    assert 0.001 < frac < 0.05, frac  # spots, not a global brightening
    n_spots = cv2.connectedComponents(glint[0].astype(np.uint8))[0] - 1
    assert n_spots >= 5
    grid = np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1).astype(np.float64)
    # Left <- right: the same surface point, seen by the other lens.
    disp = wet.K[0, 0] * wet.stereo.baseline_mm / dry.depth[0]
    to_right = grid - np.stack([disp, np.zeros_like(disp)], -1)
    inside_r = to_right[..., 0] >= 0
    # Frame 0 <- frame 1 along the GT flow: the same surface point one frame later.
    to_next = grid + dry.flow_fwd[0]
    inside_n = ~dry.occlusion[0]
    # Control: a fixed-to-tissue feature (dark vessels) keeps its place under the same warps.
    vessel = [dry.left[0].mean(-1) < np.percentile(dry.left[0].mean(-1), 10)]
    vessel_r = dry.right[0].mean(-1) < np.percentile(dry.right[0].mean(-1), 10)
    vessel_n = dry.left[1].mean(-1) < np.percentile(dry.left[1].mean(-1), 10)
    iou_vessel_lr = _iou(vessel[0] & inside_r, _warp(vessel_r.astype(np.uint8), to_right).astype(bool) & inside_r)
    iou_vessel_t = _iou(vessel[0] & inside_n, _warp(vessel_n.astype(np.uint8), to_next).astype(bool) & inside_n)
    iou_glint_lr = _iou(glint[0] & inside_r, _warp(glint_r.astype(np.uint8), to_right).astype(bool) & inside_r)
    iou_glint_t = _iou(glint[0] & inside_n, _warp(glint[1].astype(np.uint8), to_next).astype(bool) & inside_n)
    print(
        f"IoU after the GT warp: vessels L/R {iou_vessel_lr:.2f}, t/t+1 {iou_vessel_t:.2f}; "
        f"glints L/R {iou_glint_lr:.2f}, t/t+1 {iou_glint_t:.2f}"
    )
    assert iou_vessel_lr > 0.6 and iou_vessel_t > 0.6
    assert iou_glint_lr < 0.7 * iou_vessel_lr and iou_glint_t < 0.7 * iou_vessel_t
    # What that does to a matcher: photo-consistency of the same surface point breaks on the glints.
    m = glint[0] & inside_r
    right_at = {k: _warp(c.right[0], to_right).astype(float) for k, c in (("dry", dry), ("wet", wet))}
    res_dry = np.abs(dry.left[0].astype(float) - right_at["dry"]).mean(-1)[m]
    res_wet = np.abs(wet.left[0].astype(float) - right_at["wet"]).mean(-1)[m]
    print(f"L/R photometric residual on left glints: dry {np.median(res_dry):.1f} DN, wet {np.median(res_wet):.1f} DN")
    assert np.median(res_wet) > 3 * np.median(res_dry) + 10


def test_jpeg_quality_orders_the_error(tiny_clean):
    img = tiny_clean.left[0]

    def psnr(q: int) -> float:
        err = jpeg_roundtrip(img, q).astype(float) - img
        return float(10 * np.log10(255.0**2 / np.mean(err**2)))

    p = [psnr(q) for q in (20, 50, 90)]
    print("JPEG PSNR at quality 20/50/90:", np.round(p, 1))
    assert p[0] < p[1] < p[2] and 25 < p[0] and p[2] < 60
    clip = generate(dataclasses.replace(TINY, num_frames=1, jpeg_quality=50))
    np.testing.assert_array_equal(clip.left[0], jpeg_roundtrip(img, 50))


@pytest.mark.parametrize(
    "bad",
    [
        {"vignetting": 1.0},
        {"vignetting": -0.1},
        {"jpeg_quality": 101},
        {"noise_photons": -1.0},
        {"read_noise_dn": float("nan")},
        {"motion_blur_exposure_s": 0.2},
        {"motion_blur_samples": 0},
        {"specular_wet": -1.0},
        {"specular_wet_shininess": 0.0},
        {"fov_radius": 1.5},
        {"fov_radius": -0.2},
        {"fov_rim_px": -1.0},
    ],
)
def test_bad_realism_settings_name_the_key(bad):
    key = next(iter(bad))
    with pytest.raises(ValueError, match=f"SyntheticConfig.{key}"):
        SyntheticConfig(**bad)


def test_fov_circle_is_black_before_the_noise_and_its_mask_is_the_ground_truth(tiny_clean, tmp_path):
    from endo3r.data.synthetic import load_npz, main, save_npz

    clip = generate(dataclasses.replace(TINY, fov_radius=0.7, noise_photons=1000.0, read_noise_dn=2.0))
    clean = generate(dataclasses.replace(TINY, num_frames=1, fov_radius=0.7))
    H, W = TINY.height, TINY.width
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.hypot(u - (W - 1) / 2, v - (H - 1) / 2)
    r = 0.7 * 0.5 * np.hypot(W, H)
    np.testing.assert_array_equal(clip.fov_mask, d <= r)
    far, near = d > r + TINY.fov_rim_px, d < r - TINY.fov_rim_px
    assert far.sum() > 0.1 * H * W
    # Outside: radiance 0 plus read noise through the gamma curve, so dark but not flat (noisy like real video).
    out = clip.left[:, far].astype(np.float64)
    assert out.mean() < 25 and out.std() > 2 and clip.right[:, far].mean() < 25
    # Inside, beyond the rim: exactly the clip without the circle (noise-free: Poisson draws depend on the values).
    np.testing.assert_array_equal(clean.left[0][near], tiny_clean.left[0][near])
    assert clean.left[0][far].max() == 0
    for key in ("depth", "flow_fwd", "occlusion", "dynamic", "T_wc", "K"):
        np.testing.assert_array_equal(getattr(clip, key), getattr(tiny_clean, key), err_msg=key)
    np.testing.assert_array_equal(load_npz(save_npz(clip, tmp_path / "c.npz")).fov_mask, clip.fov_mask)
    # Every realism field is a CLI flag.
    out = main(["--out", str(tmp_path / "cli"), "--frames", "1", "--width", "40", "--height", "32",
                "--fov-radius", "0.6", "--read-noise-dn", "1.5", "--jpeg-quality", "90"])  # fmt: skip
    got = load_npz(out)
    np.testing.assert_array_equal(got.fov_mask, generate(
        SyntheticConfig(num_frames=1, width=40, height=32, fov_radius=0.6)).fov_mask)  # fmt: skip
    assert got.left[0][~got.fov_mask].mean() < 25
