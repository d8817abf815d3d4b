"""Pins of PnP, focal, epipolar, alignment and depth behaviour the other geometry tests leave open: an anisotropic
K, points behind the camera, the validation of bad input, the confidence selection, the RANSAC options that reach
pycolmap, the Weiszfeld step itself, views with different intrinsics, and the fits' weights and degenerate cases."""

import logging
import math

import numpy as np
import pytest
import torch
from _geom_scene import rigid, to_t
from test_geom_epipolar import K as K_EPI
from test_geom_epipolar import _two_views
from test_geom_focal import _pointmap
from test_geom_pnp import H, W, _errors, _scene
from test_geom_pnp import K as K_PNP

from endo3r.geometry.align import fit_scale, fit_scale_shift, sim3_matrix, umeyama_sim3
from endo3r.geometry.camera import depth_to_pts3d_cam, invert_T, project, transform_points
from endo3r.geometry.depth import depth_from_pointmap
from endo3r.geometry.epipolar import essential_from_poses, sampson_distance
from endo3r.geometry.focal import estimate_focal
from endo3r.geometry.pnp import solve_pnp, solve_pnp_pointmap

# ---------------------------------------------------------------------------------------------------------------- PnP


def _anisotropic_scene():
    """The PnP test scene re-rendered with fx != fy (non-square pixels), and that K."""
    Xw, uv, T_cw, _ = _scene()
    K = np.array([[60.0, 0, W / 2], [0, 75.0, H / 2], [0, 0, 1]])
    Xc = Xw @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv = Xc[:, :2] / Xc[:, 2:] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
    return Xw, uv, K, T_cw


@pytest.mark.parametrize("backend", ["pycolmap", "opencv"])
def test_pnp_uses_fx_and_fy_each_on_its_own_axis(backend):
    # every other PnP test has fx = fy, where swapping the two (in the pycolmap camera or the inlier test) is silent
    Xw, uv, K, T_cw = _anisotropic_scene()
    T, inl = solve_pnp(Xw, uv, K, backend=backend)
    dt, dr = _errors(T, T_cw)
    assert dt < 1e-3 and dr < 1e-4
    assert inl.all()


@pytest.mark.parametrize("backend", ["pycolmap", "opencv"])
def test_a_point_behind_the_camera_is_never_an_inlier(backend):
    """A point mirrored through the camera centre projects to the same pixel, from behind: not a correspondence."""
    Xw, uv, T_cw, _ = _scene()
    T_wc = np.linalg.inv(T_cw)
    behind = np.arange(0, len(Xw), 10)
    Xc = Xw[behind] @ T_cw[:3, :3].T + T_cw[:3, 3]
    Xw = Xw.copy()
    Xw[behind] = -Xc @ T_wc[:3, :3].T + T_wc[:3, 3]
    T, inl = solve_pnp(Xw, uv, K_PNP, backend=backend)
    dt, dr = _errors(T, T_cw)
    assert dt < 1e-3 and dr < 1e-4
    assert not inl[behind].any()
    assert inl[np.setdiff1d(np.arange(len(Xw)), behind)].all()


def test_the_inlier_mask_is_the_reprojection_error_against_max_error_px():
    # exact correspondences, a third displaced by 1.5 px and a third by 3 px: with a 2 px threshold the first two
    # groups are inliers and the third is not, whatever RANSAC did internally
    Xw, uv, T_cw, rng = _scene()
    shift = np.zeros(len(uv))
    shift[1::3], shift[2::3] = 1.5, 3.0
    angle = rng.uniform(0, 2 * np.pi, len(uv))  # random directions: no net pull on the pose
    noisy = uv + shift[:, None] * np.c_[np.cos(angle), np.sin(angle)]
    _, inl = solve_pnp(Xw, noisy, K_PNP, max_error_px=2.0)
    np.testing.assert_array_equal(inl, shift < 2.0)


def test_solve_pnp_rejects_bad_input_naming_the_argument():
    Xw, uv, _, _ = _scene()
    conf = np.ones(len(Xw))
    with pytest.raises(ValueError, match=r"K must have shape \(3, 3\)"):
        solve_pnp(Xw, uv, np.c_[K_PNP, np.zeros(3)])
    with pytest.raises(ValueError, match="must have the same N"):
        solve_pnp(Xw, uv[:-1], K_PNP)
    with pytest.raises(ValueError, match=r"conf must have shape"):
        solve_pnp(Xw, uv, K_PNP, conf=conf[:-1])
    with pytest.raises(ValueError, match="ransac_points must be >= 4"):
        solve_pnp(Xw, uv, K_PNP, ransac_points=3)
    with pytest.raises(ValueError, match="max_trials must be >= 1"):
        solve_pnp(Xw, uv, K_PNP, max_trials=0)
    with pytest.raises(ValueError, match=r"pts3d_world must have shape \(H, W, 3\)"):
        solve_pnp_pointmap(Xw, K_PNP)


def test_non_finite_points_or_pixels_are_dropped_not_fed_to_the_solver():
    Xw, uv, T_cw, _ = _scene()
    Xw, uv = Xw.copy(), uv.copy()
    Xw[0::7, 0] = np.nan  # one coordinate of the point is enough to make it unusable
    uv[3::7, 1] = np.inf
    T, inl = solve_pnp(Xw, uv, K_PNP)
    dt, dr = _errors(T, T_cw)
    assert dt < 1e-3 and dr < 1e-4
    assert not inl[0::7].any() and not inl[3::7].any()
    assert inl.sum() == len(Xw) - len(Xw[0::7]) - len(Xw[3::7])
    # and they do not count as usable: 3 finite correspondences are too few, whatever the others hold
    X3, uv3, _, _ = _scene()
    X3, uv3 = X3.copy(), uv3.copy()
    X3[3:, 2] = np.nan
    with pytest.raises(ValueError, match="at least 4 valid correspondences, got 3"):
        solve_pnp(X3, uv3, K_PNP)
    X3, uv3, _, _ = _scene()
    uv3 = uv3.copy()
    uv3[3:, 0] = np.nan
    with pytest.raises(ValueError, match="at least 4 valid correspondences, got 3"):
        solve_pnp(X3, uv3, K_PNP)


def test_conf_thresh_drops_good_points_below_it_and_keeps_those_at_it():
    """The confidence, not the geometry, decides: exact correspondences under the threshold are not inliers."""
    Xw, uv, T_cw, _ = _scene()
    pm = Xw.reshape(H, W, 3)
    conf = np.full((H, W), 2.0)  # at the threshold: kept
    conf[:, :10] = 1.0  # the left columns (not rows: a transposed conf would drop other pixels)
    T, inl = solve_pnp_pointmap(torch.as_tensor(pm), K_PNP, conf=torch.as_tensor(conf), conf_thresh=2.0)
    dt, dr = _errors(T, T_cw)
    assert dt < 1e-3 and dr < 1e-4
    np.testing.assert_array_equal(inl, conf >= 2.0)


def test_max_points_keeps_that_many_distinct_correspondences_and_the_seed_picks_them():
    Xw, uv, _, _ = _scene()
    _, inl0 = solve_pnp(Xw, uv, K_PNP, max_points=500, seed=0)
    _, inl1 = solve_pnp(Xw, uv, K_PNP, max_points=500, seed=1)
    # exact correspondences: every selected one is an inlier, so the mask is the selection itself
    assert inl0.sum() == 500 and inl1.sum() == 500
    assert (inl0 != inl1).any()  # another seed, another uniform subsample


def test_the_ransac_subset_is_spread_over_all_the_points_not_their_first_ones():
    """3072 points, RANSAC on 1024: with the first 1200 (the top rows) outliers, a subset of the first 1024 would see
    no inlier at all; a uniform one sees the 60 % inlier ratio of the whole set."""
    Xw, uv, T_cw, rng = _scene(seed=3)
    Xw = Xw.copy()
    Xw[:1200] += rng.uniform(-30, 30, (1200, 3))
    T, inl = solve_pnp(Xw, uv, K_PNP, ransac_points=1024)
    dt, dr = _errors(T, T_cw)
    assert dt < 0.1 and dr < 2e-3  # 0.02 mm: the two outliers that land within 2 px pull a little
    assert inl[1200:].all() and inl[:1200].mean() < 0.05


def test_pycolmap_ransac_gets_the_trial_bounds_threshold_and_seed_asked_for(monkeypatch):
    import pycolmap

    seen = []
    real = pycolmap.estimate_absolute_pose

    def spy(points2D, points3D, camera, options):
        seen.append((options.ransac.max_num_trials, options.ransac.min_num_trials, options.ransac.random_seed))
        seen.append((options.ransac.max_error, camera.focal_length_x, camera.focal_length_y))
        return real(points2D, points3D, camera, options)

    monkeypatch.setattr(pycolmap, "estimate_absolute_pose", spy)
    Xw, uv, K, _ = _anisotropic_scene()
    solve_pnp(Xw, uv, K, max_trials=5000, seed=7, max_error_px=1.5)
    solve_pnp(Xw, uv, K, max_trials=40, seed=3)
    # the minimum never exceeds the cap: 100, or the cap itself when it is lower
    assert seen[0] == (5000, 100, 7) and seen[2] == (40, 40, 3)
    assert seen[1] == (1.5, 60.0, 75.0)


# -------------------------------------------------------------------------------------------------------------- focal


def test_one_weiszfeld_step_is_the_l2_focal_reweighted_by_the_inverse_residual_norm():
    """n_iters counts IRLS steps after the closed-form L2 fit: n_iters=0 is that fit, n_iters=1 one reweighting."""
    pts, g = _pointmap(40.0, H=5, W=6, B=1, seed=4)
    pts = pts + torch.randn(pts.shape, generator=g, dtype=torch.float64)  # off the rays: the steps differ
    v, u = torch.meshgrid(torch.arange(5.0), torch.arange(6.0), indexing="ij")
    c = torch.stack([u - 3.0, v - 2.5], -1).reshape(-1, 2).double()  # centred on the default (W/2, H/2)
    r = (pts[0, ..., :2] / pts[0, ..., 2:]).reshape(-1, 2)
    f0 = (r * c).sum() / (r * r).sum()
    w = 1.0 / (c - f0 * r).norm(dim=-1)
    f1 = (w * (r * c).sum(-1)).sum() / (w * (r * r).sum(-1)).sum()
    torch.testing.assert_close(estimate_focal(pts, n_iters=0)[0], f0, rtol=1e-12, atol=0)
    torch.testing.assert_close(estimate_focal(pts, n_iters=1)[0], f1, rtol=1e-12, atol=0)


def test_focal_conf_weights_the_pixels_and_a_negative_conf_counts_as_zero():
    """Two halves consistent with different focals: the weighted L1 fit follows the heavier half."""
    pts_a, _ = _pointmap(60.0, B=1, seed=5)
    pts_b, _ = _pointmap(90.0, B=1, seed=6)
    left = torch.zeros(1, 48, 64, dtype=torch.bool)
    left[..., :32] = True
    pts = torch.where(left[..., None], pts_a, pts_b)
    conf = torch.where(left, 3.0, 1.0).double()
    assert float(estimate_focal(pts, conf=conf, n_iters=30)) == pytest.approx(60.0, rel=1e-3)
    assert float(estimate_focal(pts, conf=4.0 - conf, n_iters=30)) == pytest.approx(90.0, rel=1e-3)
    # negative weights are clamped to 0, not subtracted: the right half alone gives its focal exactly
    assert float(estimate_focal(pts, conf=torch.where(left, -1.0, 1.0).double())) == pytest.approx(90.0, rel=1e-9)


def test_focal_ignores_pixels_on_or_behind_the_camera_plane_or_with_any_non_finite_coordinate():
    pts, _ = _pointmap(70.0, B=1, seed=7)
    bad = pts.clone()
    bad[0, 0, :8, 2] = 0.0
    bad[0, 1, :8, 2] = -0.5  # just behind: a validity test of z > -1 would keep it
    bad[0, 2, :8, 0] = float("nan")  # x alone non-finite
    bad[0, 3, :8, 1] = float("inf")
    est = estimate_focal(bad)
    assert float(est) == pytest.approx(70.0, rel=1e-9)


def test_focal_gradient_stays_finite_with_pixels_on_the_camera_plane():
    """estimate_K backpropagates through the focal; a z = 0 pixel must not turn the gradient into NaN."""
    pts, _ = _pointmap(70.0, B=1, seed=8)
    pts[0, 0, :4, 2] = 0.0
    pts.requires_grad_()
    estimate_focal(pts).sum().backward()
    assert torch.isfinite(pts.grad).all()


def test_focal_warns_only_when_a_pointmap_is_empty(caplog):
    pts, _ = _pointmap(60.0, B=2)
    with caplog.at_level(logging.WARNING, logger="endo3r.geometry.focal"):
        estimate_focal(pts)
    assert caplog.records == []


# ----------------------------------------------------------------------------------------------------------- epipolar


def test_essential_matrix_has_a_unit_baseline_whatever_the_baseline_length():
    # ||[t]_x R||_F = sqrt(2) |t| for any rotation: sqrt(2) exactly when t is normalised
    _, _, T0, T1 = _two_views()
    T1_far = T1.clone()
    T1_far[:3, 3] *= 40.0
    for Tb in (T1, T1_far):
        assert float(torch.linalg.matrix_norm(essential_from_poses(T0, Tb))) == pytest.approx(math.sqrt(2), rel=1e-12)


def test_a_tiny_baseline_is_still_rejected_like_a_long_one():
    """The Sampson distance does not depend on the baseline length: 1e-5 mm must not fall into the no-baseline case."""
    T0 = torch.eye(4, dtype=torch.float64)
    T1 = torch.eye(4, dtype=torch.float64)
    Kf = torch.tensor([[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]], dtype=torch.float64)
    uv0 = torch.tensor([[10.0, 12.0], [50.0, 33.0]], dtype=torch.float64)
    uv1 = uv0 + torch.tensor([[3.0, 2.0], [-1.0, -4.0]], dtype=torch.float64)
    for baseline in (7.0, 1e-5):
        T1[0, 3] = baseline  # along x: the distance is |dv| / sqrt(2)
        d = sampson_distance(uv0, uv1, T0, T1, Kf)
        torch.testing.assert_close(d, torch.tensor([2.0, 4.0], dtype=torch.float64) / math.sqrt(2.0))


def test_sampson_distance_with_two_different_intrinsics_and_symmetry_of_the_views():
    g = torch.Generator().manual_seed(5)
    pts_w = torch.rand(20, 3, generator=g, dtype=torch.float64) * 20 + torch.tensor([-10.0, -10.0, 40.0])
    _, _, T0, T1 = _two_views()
    K1 = torch.tensor([[120.0, 0, 20.0], [0, 110.0, 35.0], [0, 0, 1]], dtype=torch.float64)
    uv0 = project(transform_points(invert_T(T0), pts_w), K_EPI)
    uv1 = project(transform_points(invert_T(T1), pts_w), K1)
    assert sampson_distance(uv0, uv1, T0, T1, K_EPI, K1=K1).abs().max() < 1e-9
    moved = uv1 + torch.randn(20, 2, generator=g, dtype=torch.float64)
    d = sampson_distance(uv0, moved, T0, T1, K_EPI, K1=K1)
    assert d.min() > 1e-3
    # the Sampson distance is symmetric in the two views: swapping them (F -> F^T) gives the same value
    torch.testing.assert_close(sampson_distance(moved, uv0, T1, T0, K1, K1=K_EPI), d, rtol=1e-10, atol=1e-12)


def test_sampson_distance_rejects_mismatched_correspondences():
    uv = torch.zeros(4, 2, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    with pytest.raises(ValueError, match="uv0 and uv1 must have the same shape"):
        sampson_distance(uv, uv[:3], T, T, K_EPI)
    with pytest.raises(ValueError, match="uv0 and uv1 must have the same shape"):
        sampson_distance(torch.zeros(4, 3), torch.zeros(4, 3), T, T, K_EPI)


# -------------------------------------------------------------------------------------------------------------- align


def test_umeyama_of_a_mirror_flips_the_direction_of_least_spread():
    """dst = diag(1, 1, -1) src with src spread most along x, least along z: the best proper rotation is the
    identity (flip z back, the cheapest axis) and s = (var_x + var_y - var_z) / (var_x + var_y + var_z)."""
    g = torch.Generator().manual_seed(6)
    src = torch.randn(200, 3, generator=g, dtype=torch.float64)
    # zero-mean orthonormal columns, scaled: the spread is exactly 10, 5 and 1 along x, y and z, with no correlation
    q, _ = torch.linalg.qr(src - src.mean(0))
    src = q * torch.tensor([10.0, 5.0, 1.0], dtype=torch.float64)
    dst = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    s, R, t = umeyama_sim3(src, dst)
    torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-10)
    assert float(s) == pytest.approx((100.0 + 25.0 - 1.0) / 126.0, rel=1e-10)
    torch.testing.assert_close(t, torch.zeros(3, dtype=torch.float64), rtol=0, atol=1e-10)


def test_umeyama_weights_silence_outliers_in_the_translation_too():
    g = torch.Generator().manual_seed(7)
    src = torch.randn(30, 3, generator=g, dtype=torch.float64) * 10
    T = to_t(rigid(0.6, [0.2, 1.0, -0.4], [3.0, -8.0, 5.0]))
    dst = 1.7 * src @ T[:3, :3].T + T[:3, 3]
    src, dst = src.clone(), dst.clone()
    src[:4] += 50.0  # outliers in the source, weighted out: the centroids must be weighted on both sides
    w = torch.ones(30, dtype=torch.float64)
    w[:4] = 0
    s, R, t = umeyama_sim3(src, dst, weights=w)
    assert float(s) == pytest.approx(1.7, rel=1e-10)
    torch.testing.assert_close(t, T[:3, 3], rtol=0, atol=1e-9)


def test_umeyama_needs_three_points_and_some_weight():
    src = torch.tensor([[0.0, 0, 0], [10.0, 0, 0], [0, 7.0, 0]], dtype=torch.float64)
    T = to_t(rigid(0.3, [1.0, 1.0, 0.0], [1.0, 2.0, 3.0]))
    s, R, t = umeyama_sim3(src, 2.0 * src @ T[:3, :3].T + T[:3, 3])  # three points fix a similarity
    assert float(s) == pytest.approx(2.0, rel=1e-10)
    torch.testing.assert_close(R, T[:3, :3], rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="weights sum to zero"):
        umeyama_sim3(src, src, weights=torch.zeros(3, dtype=torch.float64))
    batch = torch.stack([src, src])
    with pytest.raises(ValueError, match="weights sum to zero"):  # one item of a batch is enough
        umeyama_sim3(batch, batch, weights=torch.tensor([[1.0, 1, 1], [0, 0, 0]], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"weights must have shape \(3,\)"):
        umeyama_sim3(src, src, weights=torch.ones(4, dtype=torch.float64))


def test_sim3_matrix_is_homogeneous_and_inverts():
    T = sim3_matrix(torch.tensor(2.0), to_t(rigid(0.4, [0, 1, 0], [0, 0, 0]))[:3, :3].float(), torch.ones(3))
    torch.testing.assert_close(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    x = torch.tensor([1.0, -2.0, 3.0, 1.0])
    torch.testing.assert_close(torch.linalg.inv(T) @ (T @ x), x)


def test_fit_scale_uses_the_weights_and_gives_zero_for_no_prediction_energy():
    pred = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    target = torch.tensor([2.0, 4.0, 6.0, 100.0], dtype=torch.float64)
    w = torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    assert float(fit_scale(pred, target, w)) == pytest.approx(2.0, rel=1e-12)
    # unequal weights: the minimiser of sum w (s p - t)^2 is sum w p t / sum w p^2
    w2 = torch.tensor([3.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    assert float(fit_scale(pred, target, w2)) == pytest.approx((3 * 2 + 400) / (3 + 16), rel=1e-12)
    zero = fit_scale(torch.zeros(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64))
    assert float(zero) == 0.0


def test_fit_scale_shift_of_a_prediction_constant_up_to_rounding_is_the_singular_fallback():
    # relative spread 1e-10 (variance 1e-20 of the mean square, under eps = 1e-12): s is exactly 0, b the mean target
    pred = 1.0 + 1e-10 * torch.tensor([1.0, -1.0, 2.0, -2.0], dtype=torch.float64)
    target = torch.tensor([1.0, 2.0, 3.0, 6.0], dtype=torch.float64)
    s, b = fit_scale_shift(pred, target)
    assert float(s) == 0.0 and float(b) == 3.0


# -------------------------------------------------------------------------------------------------------------- depth


def test_depth_from_pointmap_keeps_the_pointmap_dtype_and_validates_its_shape():
    K = torch.tensor([[50.0, 0, 8.0], [0, 50.0, 6.0], [0, 0, 1]])
    depth = 20 + 30 * torch.rand(1, 12, 16, generator=torch.Generator().manual_seed(10))
    T_wc = to_t(rigid(0.2, [0, 1, 0], [1, 2, 3]))[None]
    pts = transform_points(T_wc.float(), depth_to_pts3d_cam(depth, K))
    out = depth_from_pointmap(pts, invert_T(T_wc))  # a float64 pose with a float32 pointmap
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, depth, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match=r"pts3d_world must have shape \(B, H, W, 3\)"):
        depth_from_pointmap(torch.zeros(1, 12, 3), torch.eye(4)[None])
