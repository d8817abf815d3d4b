"""Image formation after the radiance: lens vignetting, Poisson-Gaussian sensor noise, tone map, JPEG compression.

Every function here changes pixel values only; the geometry (depth, flow, masks) of a clip is untouched, so its
ground truth stays the geometric truth. Each effect is the identity at its "off" value and is skipped entirely then,
which keeps a clip rendered with the defaults bit-for-bit identical to one rendered before the effects existed.

Units: radiance is linear and 1.0 is full exposure (it saturates the sensor); DN are 8-bit digital numbers, so
read noise is quoted on the linear 0..255 scale of the raw signal, before the tone curve.
"""

from __future__ import annotations

import cv2
import numpy as np


def vignetting_gain(K: np.ndarray, width: int, height: int, strength: float) -> np.ndarray:
    """Relative illumination of each pixel: 1 at the principal point, 1 - strength at the farthest image corner.

    The fall-off is quadratic in the distance from the principal point (the leading term of the cos^4 law and of
    the usual polynomial vignetting models), normalised by the distance to the farthest corner.

    Args:
        K: (3, 3) intrinsics of the view (its principal point is the centre of the fall-off).
        width: image width W (px).
        height: image height H (px).
        strength: fraction of light lost at the farthest corner, in [0, 1).

    Returns:
        (H * W,) float32 gain, row-major like the renderer's pixel columns.
    """
    if not 0.0 <= strength < 1.0:
        raise ValueError(f"SyntheticConfig.vignetting: expected a fraction in [0, 1), got {strength!r}")
    cx, cy = float(K[0, 2]), float(K[1, 2])
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    r2 = (u - cx) ** 2 + (v - cy) ** 2
    corners = [(x - cx) ** 2 + (y - cy) ** 2 for x in (0.0, width - 1.0) for y in (0.0, height - 1.0)]
    return (1.0 - strength * r2 / max(corners)).astype(np.float32).ravel()


def sensor_noise(
    radiance: np.ndarray, photons_full: float, read_noise_dn: float, rng: np.random.Generator
) -> np.ndarray:
    """Poisson-Gaussian sensor noise on linear radiance (any shape).

    A pixel at radiance r collects Poisson(min(r, 1) * photons_full) photo-electrons (the well saturates at full
    exposure), read out on the 0..255 DN scale with additive Gaussian read noise. In DN the variance is therefore
    255^2 r / photons_full + read_noise_dn^2: shot noise grows with the signal, read noise does not.

    Args:
        radiance: linear radiance (1 = full exposure), float32.
        photons_full: photo-electrons at full exposure (> 0); 0 leaves shot noise out.
        read_noise_dn: standard deviation of the read noise (DN, linear 8-bit scale); 0 leaves it out.
        rng: the random stream of this view and frame.

    Returns:
        Noisy linear radiance of the same shape, float32 (not clipped: the tone map clips).
    """
    out = np.clip(radiance, 0.0, 1.0)
    if photons_full > 0:
        out = rng.poisson(out.astype(np.float64) * photons_full) / photons_full
    if read_noise_dn > 0:
        out = out + rng.normal(0.0, read_noise_dn / 255.0, size=out.shape)
    return out.astype(np.float32)


def jpeg_roundtrip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """Encode and decode an (H, W, 3) uint8 RGB image as baseline JPEG at `quality` (1..100), as a video codec's
    intra frames or a frame grabber's JPEG stream would."""
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"SyntheticConfig.jpeg_quality: expected 1..100 (or 0 for off), got {quality!r}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("cv2.imencode failed to write a JPEG")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def fov_gain(width: int, height: int, radius: float, rim_px: float) -> np.ndarray:
    """Transmission of the scope's image circle: 1 inside, 0 outside, a linear soft rim `rim_px` wide.

    The circle is centred on the image centre ((W - 1) / 2, (H - 1) / 2) with radius `radius` times the
    half-diagonal; the rim is centred on the circle, so the gain is 0.5 exactly on it (the ground-truth boundary:
    `fov_gain(...) >= 0.5` is the inside, see `fov_mask`).

    Args:
        width: image width W (px).
        height: image height H (px).
        radius: circle radius as a fraction of the half-diagonal, in (0, 1].
        rim_px: width of the soft rim (px); 0 = a hard edge.

    Returns:
        (H * W,) float32 gain, row-major like the renderer's pixel columns.
    """
    if not 0.0 < radius <= 1.0:
        raise ValueError(f"SyntheticConfig.fov_radius: expected a fraction in (0, 1] (or 0 for off), got {radius!r}")
    if not rim_px >= 0.0:
        raise ValueError(f"SyntheticConfig.fov_rim_px: expected >= 0 px, got {rim_px!r}")
    d = _centre_distance(width, height)
    r = radius * 0.5 * np.hypot(width, height)
    if rim_px > 0:
        gain = np.clip(0.5 + (r - d) / rim_px, 0.0, 1.0)
    else:
        gain = (d <= r).astype(np.float64)
    return gain.astype(np.float32).ravel()


def fov_mask(width: int, height: int, radius: float) -> np.ndarray:
    """(H, W) bool ground-truth field of view: pixel centres within the image circle (all True when radius = 0)."""
    if radius == 0:
        return np.ones((height, width), bool)
    return _centre_distance(width, height) <= radius * 0.5 * np.hypot(width, height)


def _centre_distance(width: int, height: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.hypot(u - 0.5 * (width - 1), v - 0.5 * (height - 1))
