"""Scaramuzza omnidirectional model: projection round trips, the per-ray solve against an exact polynomial root,
and undistortion of a rendered stripe pattern against its analytic pinhole image."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from endo3r.backends.omni import cam2world, pinhole_view, rho_max, scaled, undistort_maps, world2cam
from endo3r.data.layouts import C3VD_OMNI
from endo3r.data.schema import OmniCamera

# C3VD's calibration (as third-party C3VD loaders give it), with a made-up skew so the stretch matrix is exercised.
C3VD = dataclasses.replace(C3VD_OMNI, d=2e-4, e=-3e-4)


def grid(w: int, h: int, step: int = 1) -> np.ndarray:
    u, v = np.meshgrid(np.arange(0, w, step, dtype=np.float64), np.arange(0, h, step, dtype=np.float64))
    return np.stack([u, v], axis=-1)


def test_cam2world_world2cam_round_trip_over_the_image():
    pix = grid(C3VD.width, C3VD.height, 3)
    rays = cam2world(C3VD, pix)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    back, valid = world2cam(C3VD, rays * 37.0)  # points at any distance project like their rays
    assert valid.all()
    assert np.abs(back - pix).max() < 1e-3


def test_cam2world_matches_the_model_equations():
    # Hand-evaluated on one pixel: sensor point A^-1 (p - c), ray (u, v, poly(rho)).
    p = np.array([1200.0, 100.0])
    A = np.array([[C3VD.c, C3VD.d], [C3VD.e, 1.0]])
    u, v = np.linalg.solve(A, p - [C3VD.cx, C3VD.cy])
    rho = np.hypot(u, v)
    z = C3VD.a0 + C3VD.a2 * rho**2 + C3VD.a3 * rho**3 + C3VD.a4 * rho**4
    expect = np.array([u, v, z]) / np.linalg.norm([u, v, z])
    np.testing.assert_allclose(cam2world(C3VD, p), expect, atol=1e-14)
    # Right of and below the centre = +x and +y in OpenCV axes, and forward z.
    assert expect[0] > 0 and expect[1] < 0 and expect[2] > 0


def test_world2cam_against_exact_polynomial_roots():
    rng = np.random.default_rng(0)
    phi_max = np.arctan2(rho_max(C3VD), np.polyval([C3VD.a4, C3VD.a3, C3VD.a2, 0, C3VD.a0], rho_max(C3VD)))
    phi = rng.uniform(0.0, 0.95 * phi_max, 300)
    az = rng.uniform(-np.pi, np.pi, 300)
    rays = np.stack([np.sin(phi) * np.cos(az), np.sin(phi) * np.sin(az), np.cos(phi)], axis=-1)
    pix, valid = world2cam(C3VD, rays)
    assert valid.all()
    A = np.array([[C3VD.c, C3VD.d], [C3VD.e, 1.0]])
    for ray, got in zip(rays, pix):
        n = np.hypot(ray[0], ray[1])
        # z(rho) / rho = Z / n: a0 + (a1 - Z/n) rho + a2 rho^2 + a3 rho^3 + a4 rho^4 = 0, smallest positive root.
        roots = np.roots([C3VD.a4, C3VD.a3, C3VD.a2, C3VD.a1 - ray[2] / n, C3VD.a0])
        real = roots[(np.abs(roots.imag) < 1e-9) & (roots.real > 0)].real
        rho = real.min()
        expect = A @ (rho * ray[:2] / n) + [C3VD.cx, C3VD.cy]
        assert np.abs(got - expect).max() < 1e-6


def test_optical_axis_and_out_of_domain_rays():
    pix, valid = world2cam(C3VD, np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, -0.2], [1.0, 0.0, -5.0]]))
    np.testing.assert_allclose(pix[0], [C3VD.cx, C3VD.cy], atol=1e-12)
    # This fit stays monotone to rho_max ~ 1088 px, about 134 degrees off axis: 101 degrees is inside the domain,
    # 169 degrees and straight back are not.
    assert valid.tolist() == [True, False, True, False]
    assert np.isnan(pix[1]).all() and np.isnan(pix[3]).all()


def test_negative_a0_is_ocamcalib_sign_of_the_same_camera():
    flipped = dataclasses.replace(C3VD, a0=-C3VD.a0, a2=-C3VD.a2, a3=-C3VD.a3, a4=-C3VD.a4)
    pix = grid(C3VD.width, C3VD.height, 50)
    np.testing.assert_allclose(cam2world(flipped, pix), cam2world(C3VD, pix), atol=1e-15)


def render_stripes(omni: OmniCamera, z0: float, xs: np.ndarray, sigma: float) -> np.ndarray:
    """float32 omni image of a fronto-parallel plane Z = z0 with Gaussian stripes at X = xs (mm)."""
    rays = cam2world(omni, grid(omni.width, omni.height))
    X = z0 * rays[..., 0] / rays[..., 2]
    img = np.exp(-0.5 * ((X[..., None] - xs) / sigma) ** 2).sum(-1)
    return np.where(rays[..., 2] > 0, img, 0.0).astype(np.float32)


def stripe_columns(img: np.ndarray, x_expect: float, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-row intensity centroid of the stripe near column x_expect -> (rows, columns)."""
    c0 = int(round(x_expect))
    cols = np.arange(c0 - half, c0 + half + 1)
    patch = img[:, cols].astype(np.float64)
    total = patch.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.arange(img.shape[0]), np.where(total > 0, (patch * cols).sum(1) / total, np.nan)


def test_undistort_maps_make_lines_straight_and_in_place():
    omni = scaled(C3VD, focal=180.0, cx=161.3, cy=126.2, width=320, height=256)
    z0, sigma = 40.0, 0.5
    xs = np.arange(-35.0, 36.0, 7.0)
    img = render_stripes(omni, z0, xs, sigma)
    K = pinhole_view(omni)
    assert K[0, 0] == pytest.approx(180.0) and (K[0, 2], K[1, 2]) == (omni.cx, omni.cy)
    mx, my, valid = undistort_maps(omni, K, (omni.width, omni.height))
    assert valid.all()  # the chosen view lies inside the omni image
    und = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    half = int(3 * sigma * K[0, 0] / z0)
    worst_fit = worst_pos = naive = 0.0
    for X in xs:
        x_pin = K[0, 0] * X / z0 + K[0, 2]  # the analytic pinhole image of the line X = const on the plane
        if not half <= x_pin < omni.width - half - 1:
            continue
        rows, cols = stripe_columns(und, x_pin, half)
        assert np.isfinite(cols).all()
        fit = np.polyfit(rows, cols, 1)
        worst_fit = max(worst_fit, np.abs(np.polyval(fit, rows) - cols).max())
        worst_pos = max(worst_pos, np.abs(cols - x_pin).max())
        # The old pinhole approximation (omni image read as K = |a0|) places the same line far off.
        r2, c2 = stripe_columns(img, x_pin, half)
        naive = max(naive, np.nanmax(np.abs(c2 - x_pin)))
    assert worst_fit < 0.06 and worst_pos < 0.1  # bilinear resampling bias of a ~2 px wide stripe
    assert naive > 3.0


def test_pinhole_view_narrows_for_a_pincushion_fit():
    omni = OmniCamera(width=160, height=128, cx=80.0, cy=63.0, a0=100.0, a2=1.5e-3)
    K = pinhole_view(omni)
    assert K[0, 0] > 100.0
    _, _, valid = undistort_maps(omni, K, (160, 128))
    assert valid.all()
    K_a0 = np.array([[100.0, 0.0, 80.0], [0.0, 100.0, 63.0], [0.0, 0.0, 1.0]])
    _, _, wider = undistort_maps(omni, K_a0, (160, 128))
    assert not wider.all()


def test_bad_models_raise():
    with pytest.raises(ValueError, match="a0 must be non-zero"):
        cam2world(dataclasses.replace(C3VD, a0=0.0), np.zeros(2))
    with pytest.raises(ValueError, match="singular"):
        cam2world(dataclasses.replace(C3VD, c=0.0, d=0.0), np.zeros(2))
    with pytest.raises(ValueError, match=r"rays must be \(\.\.\., 3\)"):
        world2cam(C3VD, np.zeros((4, 2)))
