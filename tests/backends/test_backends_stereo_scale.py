"""`reduce_depth` (fine depth -> working grid) and matching at a finer scale on an analytic slanted plane."""

from __future__ import annotations

from dataclasses import asdict

import cv2
import numpy as np
import pytest

from endo3r.backends.rectify import scale_intrinsics
from endo3r.backends.stereo_depth import ReduceParams, SGBMParams, make_stereo_backend, reduce_depth
from stages.stereo_depth import fine_sgbm

K_WORK = np.array([[60.0, 0.0, 39.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]])
WORK = (80, 64)
BASELINE = 4.5
# Plane n . X = c (mm): tilted so depth grows to the right and downwards.
NORMAL, OFFSET = np.array([-0.45, -0.2, 1.0]), 40.0
# A ridge toward the camera: the nearer of two planes n_i . X = c, depth falling to both sides of the image centre.
RIDGE = (np.array([-0.35, -0.1, 1.0]), np.array([0.35, -0.1, 1.0]))


def _rays(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    u, v = np.meshgrid(np.arange(size[0], dtype=np.float64), np.arange(size[1], dtype=np.float64))
    return np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T


def _hit(rays: np.ndarray, centre: np.ndarray, normals) -> np.ndarray:
    """Ray parameter of the nearest of the planes n . X = OFFSET (rays have z = 1, so it is the z-depth)."""
    return np.min([(OFFSET - n @ centre) / (rays @ n) for n in normals], axis=0)


def plane_depth(K: np.ndarray, size: tuple[int, int], normals=(NORMAL,)) -> np.ndarray:
    """(H, W) z-depth of the surface along each pixel's ray (pixel centres at integer coordinates)."""
    return _hit(_rays(K, size), np.zeros(3), normals)


def render(K: np.ndarray, size: tuple[int, int], cam_x: float, texture: np.ndarray, normals) -> np.ndarray:
    """RGB uint8 view of the textured surface from a camera at (cam_x, 0, 0) with the rectified axes."""
    rays = _rays(K, size)
    centre = np.array([cam_x, 0.0, 0.0])
    X = centre + rays * _hit(rays, centre, normals)[..., None]
    # Texture coordinates: plane point (x, y) in mm, 12 texels per mm, centred in the texture.
    tex_px = 12.0
    mx = (X[..., 0] * tex_px + texture.shape[1] / 2).astype(np.float32)
    my = (X[..., 1] * tex_px + texture.shape[0] / 2).astype(np.float32)
    grey = cv2.remap(texture, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    return np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    rng = np.random.default_rng(0)
    coarse = rng.uniform(0, 255, (300, 300)).astype(np.float32)
    # Band-limited: texels 4x larger than the finest rendering's pixel footprint, so no view aliases.
    return cv2.GaussianBlur(cv2.resize(coarse, (1200, 1200), interpolation=cv2.INTER_CUBIC), (0, 0), 1.5)


def test_constant_depth_is_exact():
    for s in (2, 3, 4):
        depth, valid = reduce_depth(np.full((8 * s, 10 * s), 42.5, np.float32), np.ones((8 * s, 10 * s), bool), s)
        assert depth.shape == (8, 10) and valid.all()
        np.testing.assert_array_equal(depth, np.float32(42.5))


def test_scale_one_is_the_input():
    rng = np.random.default_rng(1)
    d = rng.uniform(10, 50, (6, 7)).astype(np.float32)
    v = rng.random((6, 7)) > 0.3
    out, ok = reduce_depth(d, v, 1)
    np.testing.assert_array_equal(ok, v)
    np.testing.assert_array_equal(out, np.where(v, d, 0))


def test_slanted_plane_matches_the_working_rays():
    """The fine grid with K scaled by the pixel-centre convention: block means of inverse depth are the working
    pixels' inverse depths (inverse depth of a plane is affine in pixel coordinates), with no shift."""
    gt = plane_depth(K_WORK, WORK)
    for s in (2, 4):
        size = (WORK[0] * s, WORK[1] * s)
        fine = plane_depth(scale_intrinsics(K_WORK, WORK, size), size)
        depth, valid = reduce_depth(fine.astype(np.float32), np.ones(fine.shape[:2], bool), s)
        assert valid.all()
        np.testing.assert_allclose(depth, gt, rtol=2e-5)
        # The naive K * s (corner convention) describes rays shifted by (s - 1) / 2 fine px: measurably off.
        naive = K_WORK * np.array([[s], [s], [1]])
        shifted, _ = reduce_depth(plane_depth(naive, size).astype(np.float32), np.ones(fine.shape[:2], bool), s)
        assert np.abs(shifted / gt - 1).max() > 20 * np.abs(depth / gt - 1).max()


@pytest.mark.parametrize("scale,edge", [(2, 5), (2, 6), (4, 9), (4, 10), (4, 11)])
def test_step_edge_is_not_blended(scale, edge):
    """Each working pixel over a fore/background step gets one side's depth or is invalid, never in between."""
    fine = np.full((4 * scale, 6 * scale), 60.0, np.float32)
    fine[:, :edge] = 30.0
    depth, valid = reduce_depth(fine, np.ones(fine.shape, bool), scale)
    assert valid.any()
    assert np.all(np.isclose(depth[valid], 30.0) | np.isclose(depth[valid], 60.0))
    # Blocks wholly on one side keep their depth.
    whole_fg = (np.arange(6) + 1) * scale <= edge
    assert np.all(valid[:, whole_fg]) and np.allclose(depth[:, whole_fg], 30.0)


def test_validity_rule():
    s = 2
    fine = np.full((2, 8), 50.0, np.float32)
    valid = np.ones((2, 8), bool)
    valid[:, 0:2] = [[True, False], [False, False]]  # block 0: 1 of 4 valid -> invalid
    valid[:, 2:4] = [[True, True], [False, False]]  # block 1: 2 of 4 valid (half) -> valid
    fine[0, 4] = 80.0  # block 2: one outlier among four -> left out of the mean
    fine[:, 6:8] = [[50.0, 80.0], [80.0, 52.0]]  # block 3: two near 50 and two at 80: the lower-median side
    depth, ok = reduce_depth(fine, valid, s)
    assert ok.tolist() == [[False, True, True, True]]
    assert depth[0, 0] == 0
    np.testing.assert_allclose(depth[0, 1:3], 50.0)
    # Sorted inverse depths 1/80, 1/80, 1/52, 1/50: the lower median sample is 1/80, and only the 80s agree with it.
    assert depth[0, 3] == pytest.approx(80.0, rel=1e-6)
    # Requiring every fine pixel to agree leaves no block valid here.
    _, ok_all = reduce_depth(fine, valid, s, ReduceParams(min_valid_fraction=1.0))
    assert not ok_all.any()
    # A looser agreement blends the outlier of block 2 in (inverse-depth mean), a stricter one never does.
    loose, _ = reduce_depth(fine, valid, s, ReduceParams(max_rel_spread=1.0))
    assert loose[0, 2] == pytest.approx(1 / np.mean(1 / np.array([80.0, 50.0, 50.0, 50.0])), rel=1e-6)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="multiple of scale"):
        reduce_depth(np.ones((5, 8), np.float32), np.ones((5, 8), bool), 2)
    with pytest.raises(ValueError, match="scale"):
        reduce_depth(np.ones((4, 4), np.float32), np.ones((4, 4), bool), 0)


def _match(texture, s: int, K: np.ndarray | None = None):
    size = (WORK[0] * s, WORK[1] * s)
    K = scale_intrinsics(K_WORK, WORK, size) if K is None else K
    left, right = render(K, size, 0.0, texture, RIDGE), render(K, size, BASELINE, texture, RIDGE)
    sgbm = make_stereo_backend("sgbm", **asdict(fine_sgbm(SGBMParams(num_disparities=16), s)))
    res = sgbm(left, right, K[0, 0], BASELINE)
    return reduce_depth(res.depth_mm, res.valid, s)


def _x_shift(depth: np.ndarray, valid: np.ndarray, gt: np.ndarray) -> float:
    """Shift along x (working px) of an estimate of the ridge surface.

    Inverse depth q of each ridge side is affine in x with opposite slopes, so the error q - q_gt = bias + dx * dq/dx
    separates a ray offset dx (opposite signs on the two sides) from a constant disparity bias (same sign)."""
    q, q_gt = 1.0 / np.where(valid, depth, 1.0), 1.0 / gt
    slope = np.gradient(q_gt, axis=1)
    m = valid & (np.abs(np.arange(gt.shape[1]) - (gt.shape[1] - 1) / 2) > 3)[None, :]  # off the crease
    A = np.stack([np.ones(int(m.sum())), slope[m]], 1)
    _bias, dx = np.linalg.lstsq(A, (q - q_gt)[m], rcond=None)[0]
    return float(dx)


def test_the_shift_estimate_sees_a_quarter_pixel():
    """The corner convention (K * s) places the fine rays (s - 1) / (2 s) working px off: the estimate finds it."""
    gt = plane_depth(K_WORK, WORK, RIDGE)
    s = 2
    naive = K_WORK * np.array([[s], [s], [1]])
    fine = plane_depth(naive, (WORK[0] * s, WORK[1] * s), RIDGE).astype(np.float32)
    depth, valid = reduce_depth(fine, np.ones(fine.shape, bool), s)
    assert _x_shift(depth, valid, gt) == pytest.approx((s - 1) / (2 * s), abs=0.02)


def test_finer_matching_is_more_accurate_and_unshifted(texture):
    """SGBM on the ridge rendered at s x the working size and reduced: a fraction of the 1x error, and no x shift.

    Measured (AbsRel / dx in working px): 1x 0.023 / 1.12, 2x 0.0078 / 0.10, 4x 0.0036 / -0.01; with the corner
    convention at 4x, dx = 0.37 (the expected 3/8). SGBM's own slope-dependent bias (windows foreshortened
    differently on the two sides) shows as the 1x and 2x dx, so the geometry is checked where it has faded, at 4x.
    """
    gt = plane_depth(K_WORK, WORK, RIDGE)
    inner = np.zeros(gt.shape, bool)
    inner[6:-6, 6:-6] = True  # away from the borders, where no matcher sees both views
    out = {}
    for s in (1, 2, 4):
        depth, valid = _match(texture, s)
        m = valid & inner
        out[s] = dict(abs_rel=float(np.abs(depth[m] / gt[m] - 1).mean()), cover=float(m.sum() / inner.sum()))
        out[s]["dx"] = _x_shift(depth, m, gt)
    naive = _match(texture, 4, K_WORK * np.array([[4], [4], [1]]))
    dx_naive = _x_shift(*naive, gt)
    assert out[2]["abs_rel"] < 0.5 * out[1]["abs_rel"]
    assert out[4]["abs_rel"] < 0.7 * out[2]["abs_rel"]
    assert min(out[2]["cover"], out[4]["cover"]) > 0.9
    assert abs(out[4]["dx"]) < 0.05
    assert dx_naive > 0.3
