"""Camera model of the synthetic renderer: OpenCV pinhole + (k1, k2, p1, p2, k3) distortion.

Projection is written out in numpy (vectorised over all pixels of a frame, no per-call overhead); its inverse,
needed once per rig for the per-pixel rays, is OpenCV's iterative `undistortPoints` run to convergence.
"""

from __future__ import annotations

import cv2
import numpy as np


def distort_normalized(xn: np.ndarray, yn: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply the OpenCV 5-parameter distortion model to normalised image coordinates.

    Args:
        xn: (...) x / z of points in camera coordinates.
        yn: (...) y / z, same shape.
        dist: (5,) k1, k2, p1, p2, k3 (shorter vectors are zero-padded).

    Returns:
        (xd, yd): distorted normalised coordinates, same shape as the input.
    """
    d = np.zeros(5)
    d[: len(dist)] = np.asarray(dist, dtype=np.float64).ravel()[:5]
    k1, k2, p1, p2, k3 = d
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    return xd, yd


def project_points(X_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to raw (distorted) pixel coordinates.

    Args:
        X_cam: (..., 3) points in camera coordinates (OpenCV axes, mm).
        K: (3, 3) intrinsics.
        dist: (5,) distortion coefficients.

    Returns:
        uv: (..., 2) pixel coordinates (NaN where z <= 0), z: (...) depth of each point.
    """
    z = X_cam[..., 2]
    safe = np.where(z > 1e-9, z, np.nan)
    xd, yd = distort_normalized(X_cam[..., 0] / safe, X_cam[..., 1] / safe, dist)
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return np.stack([u, v], axis=-1), z


def pixel_rays(K: np.ndarray, dist: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame ray through the centre of every raw pixel, scaled so that z = 1.

    A point at z-depth `d` seen by pixel (v, u) is therefore `d * rays[v, u]`.

    Args:
        K: (3, 3) intrinsics of the raw image.
        dist: (5,) distortion of the raw image.
        width: image width W.
        height: image height H.

    Returns:
        (H, W, 3) float64 rays with last component 1.
    """
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pts = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
    if np.any(np.asarray(dist) != 0):
        # The default undistortPoints stops after 5 iterations (~0.1 px off at strong corners); the ground truth
        # needs the exact inverse of `distort_normalized`, so iterate to convergence.
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
        xy = cv2.undistortPoints(pts, K, np.asarray(dist, np.float64), R=None, P=None, criteria=criteria).reshape(-1, 2)
    else:
        Kinv = np.linalg.inv(K)
        xy = (pts.reshape(-1, 2) @ Kinv[:2, :2].T) + Kinv[:2, 2]
    rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    return rays.reshape(height, width, 3)
