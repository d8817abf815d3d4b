"""Analytic test scenes with exact ground truth for the data-prep backends.

A textured smooth surface z = z0 + a x + b y + c (x^2 + y^2) (world = raw left camera, mm) is ray-cast from any
pinhole camera with OpenCV distortion, so raw stereo pairs, their depth, rectified ground truth and camera-motion
flow are all exact. A 2D layered scene (background + moving disc) gives flow with known occlusions.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from endo3r.data.schema import Sequence, StereoCalibration


@dataclass
class Surface:
    """z = z0 + a x + b y + c (x^2 + y^2) in world coordinates (mm), textured on (x, y)."""

    z0: float = 55.0
    a: float = 0.15
    b: float = -0.1
    c: float = -0.004
    texels_per_mm: float = 8.0
    extent_mm: float = 60.0


@functools.lru_cache(maxsize=4)
def make_texture(size: int, seed: int = 0) -> np.ndarray:
    """Band-limited multi-scale colour texture, (size, size, 3) float32 in [0, 255]."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size, 3), np.float32)
    for sigma, amp in [(3.0, 1.0), (8.0, 1.0), (24.0, 0.8), (64.0, 0.6)]:
        # Coarse scales are drawn on a smaller grid and upsampled: same spectrum, far cheaper than a wide blur.
        f = max(1, int(sigma // 3))
        small = max(8, size // f)
        n = rng.standard_normal((small, small, 3)).astype(np.float32)
        n = cv2.GaussianBlur(n, (0, 0), sigma / f)
        n = cv2.resize(n, (size, size), interpolation=cv2.INTER_CUBIC) if f > 1 else n
        acc += amp * n / (n.std() + 1e-9)
    acc = (acc - acc.mean()) / acc.std()
    # Reddish tissue-like tint: all channels textured, red brightest.
    tint = np.array([170.0, 90.0, 80.0], np.float32)
    return np.clip(tint + 40.0 * acc, 0, 255)


def _rays(K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Undistorted normalised rays (H, W, 3) with z = 1 for every pixel of a (distorted) camera."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    n = cv2.undistortPoints(pts, K, dist, None, None, None, crit).reshape(h, w, 2)
    return np.concatenate([n, np.ones((h, w, 1))], -1)


def render_view(
    surface: Surface, texture: np.ndarray, K, dist, R_cw, t_cw, size
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast the surface from a camera X_c = R_cw X_w + t_cw.

    Returns:
        rgb (H, W, 3) uint8, depth (H, W) float32 z in the camera frame (mm, 0 = miss), pts_w (H, W, 3) world points.
    """
    R_cw = np.asarray(R_cw, np.float64)
    t_cw = np.asarray(t_cw, np.float64).ravel()
    n = _rays(np.asarray(K, np.float64), np.asarray(dist, np.float64), size)
    d = n @ R_cw  # world direction of each ray, R_cw^T n
    C = -R_cw.T @ t_cw
    s = surface
    A = s.c * (d[..., 0] ** 2 + d[..., 1] ** 2)
    B = 2 * s.c * (C[0] * d[..., 0] + C[1] * d[..., 1]) + s.a * d[..., 0] + s.b * d[..., 1] - d[..., 2]
    Cc = s.c * (C[0] ** 2 + C[1] ** 2) + s.a * C[0] + s.b * C[1] + s.z0 - C[2]
    # Root nearest the camera in the cancellation-free form (also exact where A = 0, on the optical axis).
    disc = np.maximum(B * B - 4 * A * Cc, 0.0)
    lam = 2 * Cc / (-B + np.sqrt(disc))
    X = C + lam[..., None] * d
    depth = (X @ R_cw.T + t_cw)[..., 2]
    tex_size = texture.shape[0]
    half = s.extent_mm
    mx = ((X[..., 0] + half) * s.texels_per_mm).astype(np.float32)
    my = ((X[..., 1] + half) * s.texels_per_mm).astype(np.float32)
    rgb = cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    hit = (lam > 0) & (mx >= 0) & (mx < tex_size) & (my >= 0) & (my < tex_size)
    depth = np.where(hit, depth, 0.0).astype(np.float32)
    return np.clip(rgb + 0.5, 0, 255).astype(np.uint8), depth, X


@dataclass
class StereoScene:
    """A raw stereo pair of the surface with its calibration and left depth."""

    left: np.ndarray
    right: np.ndarray
    depth_left: np.ndarray
    calib: StereoCalibration
    surface: Surface
    texture: np.ndarray


def rodrigues(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz], np.float64))[0]


def make_stereo_scene(
    size=(320, 256), ideal: bool = False, baseline_mm: float = 5.0, seed: int = 0, surface: Surface | None = None
) -> StereoScene:
    """Raw stereo rig: slightly rotated right camera, different intrinsics, mild lens distortion (unless ideal)."""
    w, h = size
    f = 0.82 * w
    K1 = np.array([[f, 0, w / 2 - 0.5 + 3.0], [0, f * 1.01, h / 2 - 0.5 - 2.0], [0, 0, 1]])
    K2 = np.array([[f * 1.01, 0, w / 2 - 0.5 - 4.0], [0, f * 1.02, h / 2 - 0.5 + 3.0], [0, 0, 1]])
    if ideal:
        K2 = K1.copy()
        D1 = np.zeros(5)
        D2 = np.zeros(5)
        R = np.eye(3)
        T = np.array([-baseline_mm, 0.0, 0.0])
    else:
        D1 = np.array([-0.08, 0.02, 0.001, -0.0005, 0.0])
        D2 = np.array([-0.06, 0.015, -0.0008, 0.0004, 0.0])
        R = rodrigues(0.01, -0.02, 0.015)
        T = np.array([-baseline_mm, 0.15, 0.1])
    surface = surface or Surface()
    texture = make_texture(int(2 * surface.extent_mm * surface.texels_per_mm), seed)
    left, depth, _ = render_view(surface, texture, K1, D1, np.eye(3), np.zeros(3), size)
    right, _, _ = render_view(surface, texture, K2, D2, R, T, size)
    calib = StereoCalibration(K_left=K1, dist_left=D1, K_right=K2, dist_right=D2, R=R, T=T, image_size=(w, h))
    return StereoScene(left, right, depth, calib, surface, texture)


def render_rectified_depth(scene: StereoScene, rect) -> np.ndarray:
    """Exact z-depth of the rectified left view: ray-cast with the rectified camera (X_rect = R1 X_left)."""
    _, depth, _ = render_view(scene.surface, scene.texture, rect.K_rect, np.zeros(5), rect.R1, np.zeros(3), rect.size)
    return depth


@dataclass
class FlowScene:
    """Two frames of a layered scene with exact forward flow and occlusion."""

    img0: np.ndarray
    img1: np.ndarray
    flow: np.ndarray  # (H, W, 2) frame0 -> frame1
    occluded: np.ndarray  # (H, W) bool: frame-0 pixel not visible in frame 1 (covered or out of view)


def make_flow_scene(size=(320, 256), seed: int = 1) -> FlowScene:
    """Background under a small similarity motion plus a textured disc moving differently over it."""
    w, h = size
    tex = make_texture(max(w, h) * 2, seed)
    bg_tex = tex[: h + 40, : w + 40]
    fg_tex = np.clip(tex[-h - 40 :, -w - 40 :][..., ::-1] * 0.8 + 40, 0, 255)
    # Background: frame0 = texture window, frame1 = texture under A1 (2x3 maps frame pixel -> texture pixel).
    A0 = np.array([[1.0, 0, 20], [0, 1.0, 20]])
    ang, sc = np.deg2rad(1.0), 1.01
    c, s = sc * np.cos(ang), sc * np.sin(ang)
    A1 = np.array([[c, -s, 20 - 2.3], [s, c, 20 + 1.7]])
    # Foreground disc: centre (cx, cy) radius r in frame 0, translated by (fx, fy) in frame 1.
    cx, cy, r = 0.45 * w, 0.5 * h, 0.18 * min(w, h)
    fdx, fdy = 6.4, -3.2

    def render(A, disc_c):
        bg = cv2.warpAffine(bg_tex, A, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        # The disc's texture moves with the disc: pixel p shows fg_tex at p - disc_c + (r + 10).
        Af = np.array([[1.0, 0, -disc_c[0] + 3 * r], [0, 1.0, -disc_c[1] + 3 * r]])
        fg = cv2.warpAffine(fg_tex, Af, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        m = (xx - disc_c[0]) ** 2 + (yy - disc_c[1]) ** 2 <= r * r
        out = np.where(m[..., None], fg, bg)
        return np.clip(out + 0.5, 0, 255).astype(np.uint8), m

    img0, m0 = render(A0, (cx, cy))
    img1, m1 = render(A1, (cx + fdx, cy + fdy))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    # Background pixel p in frame 0 shows texture point q = A0 p; in frame 1 that point is at A1^-1 q.
    q = np.stack([xx + 20, yy + 20], -1)
    M = A1[:, :2]
    p1 = (q - A1[:, 2]) @ np.linalg.inv(M).T
    flow = p1 - np.stack([xx, yy], -1)
    flow[m0] = (fdx, fdy)
    x1 = xx + flow[..., 0]
    y1 = yy + flow[..., 1]
    out_of_view = (x1 < 0) | (x1 > w - 1) | (y1 < 0) | (y1 > h - 1)
    covered = (~m0) & ((x1 - cx - fdx) ** 2 + (y1 - cy - fdy) ** 2 <= r * r)
    return FlowScene(img0, img1, flow.astype(np.float32), covered | out_of_view)


@dataclass
class ListSequence(Sequence):
    """A sequence held in memory (the frames are given, not read)."""

    items: list = None
    """The frames, in order."""

    def __len__(self) -> int:
        return len(self.items)

    def _iter_frames(self):
        yield from self.items


def amplify_depth_anything(backend, factor: float = 1e7, seen: list | None = None) -> None:
    """Scale a Depth Anything backend's raw output by `factor` (in place), noting each input shape in `seen`.

    A tiny random-weights network predicts ~1e-8; at O(1) the alignment's least-squares fits are well conditioned.
    """
    forward = backend.model.forward

    def amplified(pixel_values, **kw):
        if seen is not None:
            seen.append(tuple(pixel_values.shape))
        out = forward(pixel_values)
        out.predicted_depth = out.predicted_depth * factor
        return out

    backend.model.forward = amplified


def reference_align(preds, valid, window):
    """Whole-sequence window alignment from its definition: frame t's least-squares (s, b) onto the aligned frames
    t-window+1 .. t-1 where both are valid (solved with lstsq, independently of fit_scale_shift)."""
    out = preds.astype(np.float64).copy()
    for t in range(1, len(preds)):
        lo = max(0, t - window + 1)
        m = valid[lo:t] & valid[t][None]
        x = np.broadcast_to(preds[t], m.shape)[m].astype(np.float64)
        A = np.stack([x, np.ones_like(x)], 1)
        (s, b), *_ = np.linalg.lstsq(A, out[lo:t][m], rcond=None)
        out[t] = s * preds[t] + b
    return out
