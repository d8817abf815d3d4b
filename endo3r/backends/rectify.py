"""Stereo rectification at the working resolution (OpenCV `stereoRectify` + `initUndistortRectifyMap` + `remap`).

Accuracy choice: the rectification maps are computed directly at the working resolution from the calibration's
intrinsics scaled to that resolution (lens distortion lives in normalised coordinates, so scaling `K` is exact).
Raw images of another size are first resized to the working size with area averaging (anti-aliased) and then
remapped once. Rectifying at native resolution and resizing afterwards gives the same geometry at a few times the
cost; remapping a large image straight into a small grid aliases.

Pixel-centre convention (OpenCV `resize`): a pixel coordinate x at one resolution maps to (x + 0.5) * s - 0.5
at a resolution s times larger, so the principal point scales as cx' = (cx + 0.5) * s - 0.5.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from endo3r.data.schema import DataError, Sequence, StereoCalibration

log = logging.getLogger(__name__)

__all__ = ["FinePairs", "RectifyParams", "Rectifier", "scale_intrinsics"]


@dataclass
class RectifyParams:
    """Parameters of the rectification stage."""

    width: int = 320
    """Working width in pixels of the rectified output."""
    height: int = 256
    """Working height in pixels of the rectified output."""
    alpha: float = 0.0
    """`cv2.stereoRectify` free scaling: 0 keeps only valid pixels, 1 keeps every source pixel, -1 OpenCV default."""
    # No zero-disparity switch: the rectified views always share their principal point (CALIB_ZERO_DISPARITY),
    # because `K_rect` and `baseline_mm` (depth = f * B / (x_l - x_r)) are all a Rectifier reports; without the flag
    # the right view's cx differs and every depth would be silently off by the cx offset.


def scale_intrinsics(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """Rescale a pinhole intrinsics matrix from one image size to another.

    Args:
        K: (3, 3) intrinsics at `src_size`.
        src_size: (W, H) the intrinsics belong to.
        dst_size: (W, H) of the resized image.

    Returns:
        (3, 3) float64 intrinsics at `dst_size` (pixel-centre convention of `cv2.resize`).
    """
    sx = dst_size[0] / src_size[0]
    sy = dst_size[1] / src_size[1]
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    out = K.copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def _check_size(size: tuple[int, int]) -> None:
    if size[0] < 1 or size[1] < 1:
        raise ValueError(f"rectify: width and height must be >= 1 px, got {size[0]}x{size[1]}")


def _resize(img: np.ndarray, size: tuple[int, int], interpolation: int = cv2.INTER_AREA) -> np.ndarray:
    if (img.shape[1], img.shape[0]) == tuple(size):
        return img
    return cv2.resize(img, size, interpolation=interpolation)


class Rectifier:
    """Rectifies the stereo pairs of one sequence; built once per sequence (the maps are precomputed).

    Attributes:
        size: (W, H) working size of the rectified output.
        K_rect: (3, 3) intrinsics of the rectified left (and right) view at `size`.
        baseline_mm: distance between the rectified camera centres, mm (disparity d gives depth f * B / d).
        R1: (3, 3) rotation carrying raw-left-camera points into the rectified left frame (X_rect = R1 @ X_raw).
        valid_left: (H, W) bool, rectified left pixels that sample inside the raw image.
        valid_right: (H, W) bool, same for the right view.
    """

    def __init__(self, calib: StereoCalibration, params: RectifyParams | None = None):
        """Compute the rectification of a raw stereo calibration at the working resolution.

        Args:
            calib: raw stereo calibration (X_r = R X_l + T, mm) at `calib.image_size`.
            params: working size and alpha.
        """
        p = params or RectifyParams()
        self.params = p
        self.size = (int(p.width), int(p.height))
        _check_size(self.size)
        self.native_size = (int(calib.image_size[0]), int(calib.image_size[1]))
        self.identity = False
        K1 = scale_intrinsics(calib.K_left, self.native_size, self.size)
        K2 = scale_intrinsics(calib.K_right, self.native_size, self.size)
        D1 = np.asarray(calib.dist_left, dtype=np.float64).ravel()
        D2 = np.asarray(calib.dist_right, dtype=np.float64).ravel()
        R = np.asarray(calib.R, dtype=np.float64).reshape(3, 3)
        T = np.asarray(calib.T, dtype=np.float64).reshape(3, 1)
        R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
            K1, D1, K2, D2, self.size, R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=p.alpha
        )
        if abs(P2[1, 3]) > abs(P2[0, 3]):
            raise ValueError(
                "Rectifier: the stereo rig is vertical (the baseline is mostly along y); only horizontal rigs are "
                f"supported (T = {T.ravel().tolist()} mm)"
            )
        if P2[0, 3] >= 0:
            # Disparity x_l - x_r would be negative everywhere and every stereo match silently invalid.
            raise ValueError(
                "Rectifier: the 'right' camera sits to the left of the 'left' one (rectified P2[0, 3] = "
                f"{P2[0, 3]:.3g} must be -f * B < 0); the views are swapped or T is given right-to-left "
                f"(expected X_r = R X_l + T with T_x < 0, got T = {T.ravel().tolist()} mm)"
            )
        self.R1 = R1
        self.R2 = R2
        self.P1 = P1
        self.P2 = P2
        self.K_rect = P1[:3, :3].copy()
        # P2[0, 3] = -f * B for the rectified pair (the right camera sits at +B along the rectified x axis).
        self.baseline_mm = float(abs(P2[0, 3]) / P2[0, 0])
        self._K_left_raw = K1
        self._dist_left = D1
        self._map_l = cv2.initUndistortRectifyMap(K1, D1, R1, P1, self.size, cv2.CV_32FC1)
        self._map_r = cv2.initUndistortRectifyMap(K2, D2, R2, P2, self.size, cv2.CV_32FC1)
        self.valid_left = self._inside(self._map_l)
        self.valid_right = self._inside(self._map_r)
        # Fixed-point maps remap about twice as fast as float maps with identical bilinear weights (1/32 px).
        self._fmap_l = cv2.convertMaps(*self._map_l, cv2.CV_16SC2)
        self._fmap_r = cv2.convertMaps(*self._map_r, cv2.CV_16SC2)
        log.debug("Rectifier: size %s, baseline %.3f mm, K_rect %s", self.size, self.baseline_mm, self.K_rect.tolist())

    @classmethod
    def already_rectified(
        cls, K: np.ndarray, baseline_mm: float, native_size: tuple[int, int], params: RectifyParams | None = None
    ) -> Rectifier:
        """Rectifier for data that is already rectified: centre-crops both views to the working aspect and resizes
        them (`crop_resize`, as monocular frames are), so square pixels stay square; a plain resize would stretch a
        640x288 Hamlyn pair into 320x256 pixels 1.78 times taller than wide.

        Args:
            K: (3, 3) intrinsics of the rectified left view at `native_size`.
            baseline_mm: baseline of the rectified pair, mm.
            native_size: (W, H) of the input images.
            params: working size (alpha is ignored).
        """
        if not baseline_mm or baseline_mm <= 0:
            raise ValueError(f"Rectifier.already_rectified: baseline_mm must be > 0, got {baseline_mm}")
        self = cls.__new__(cls)
        p = params or RectifyParams()
        self.params = p
        self.size = (int(p.width), int(p.height))
        _check_size(self.size)
        self.native_size = (int(native_size[0]), int(native_size[1]))
        self.identity = True
        self.K_rect = crop_intrinsics(K, self.native_size, self.size)
        # the whole native view resized to the working size: `rectify_depth` scales it to a depth map's grid, and its
        # map through P1 (the cropped K) then samples the crop
        self._K_left_raw = scale_intrinsics(K, self.native_size, self.size)
        self._dist_left = np.zeros(5)
        self.baseline_mm = float(baseline_mm)
        self.R1 = np.eye(3)
        self.R2 = np.eye(3)
        self.P1 = np.hstack([self.K_rect, np.zeros((3, 1))])
        self.P2 = self.P1.copy()
        self.P2[0, 3] = -self.K_rect[0, 0] * self.baseline_mm
        self.valid_left = np.ones(self.size[::-1], dtype=bool)
        self.valid_right = self.valid_left
        return self

    def _inside(self, maps: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        mx, my = maps
        w, h = self.size
        return (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)

    def _check_image(self, img: np.ndarray, name: str) -> None:
        if img.ndim not in (2, 3) or img.dtype != np.uint8:
            raise ValueError(f"Rectifier: {name} must be uint8 (H, W[, 3]), got {img.dtype} {img.shape}")
        got = (img.shape[1], img.shape[0])
        if got != self.native_size:
            raise ValueError(
                f"Rectifier: {name} is {got[0]}x{got[1]}, the calibration is for "
                f"{self.native_size[0]}x{self.native_size[1]}"
            )

    def rectify_image(self, img: np.ndarray, side: str = "left") -> np.ndarray:
        """Rectify one raw view.

        Args:
            img: (H, W, 3) or (H, W) uint8 raw image at the calibration's native size.
            side: "left" or "right".

        Returns:
            (h, w[, 3]) uint8 rectified image at the working size; pixels outside the raw image are 0.
        """
        if side not in ("left", "right"):
            raise ValueError(f"Rectifier.rectify_image: side must be 'left' or 'right', got {side!r}")
        self._check_image(img, side)
        if self.identity:
            return crop_resize(img, self.size[::-1], cv2.INTER_AREA)
        small = _resize(img, self.size)
        m = self._fmap_l if side == "left" else self._fmap_r
        return cv2.remap(small, m[0], m[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def rectify_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectify a raw stereo pair.

        Args:
            left: (H, W, 3) uint8 RGB raw left image at the native size.
            right: (H, W, 3) uint8 RGB raw right image at the native size.

        Returns:
            (left_r, right_r), each (h, w, 3) uint8 at the working size.
        """
        return self.rectify_image(left, "left"), self.rectify_image(right, "right")

    def rectify_depth(
        self, depth_raw: np.ndarray, K_raw: np.ndarray | None = None, dist_raw: np.ndarray | None = None
    ) -> np.ndarray:
        """Move a z-depth map of the raw left view into the rectified left frame (for ground-truth comparison).

        For each rectified pixel u the raw pixel it samples is found through the rectification map (nearest
        neighbour, so depth never blends across edges); the raw depth there places the 3D point on the rectified
        ray of u, and its z in the rectified frame is returned. Invalid raw depth (<= 0 or non-finite) stays 0.

        Args:
            depth_raw: (H, W) z-depth in mm on the raw left grid (any resolution; `K_raw` belongs to it).
            K_raw: (3, 3) intrinsics of `depth_raw`'s grid; default: the calibration's left K scaled to it.
            dist_raw: distortion of the raw left view; default: the calibration's.

        Returns:
            (h, w) float32 z-depth in the rectified left frame at the working size, 0 where unknown.
        """
        depth_raw = np.asarray(depth_raw, dtype=np.float32)
        if depth_raw.ndim != 2:
            raise ValueError(f"Rectifier.rectify_depth: depth must be (H, W), got {depth_raw.shape}")
        grid = (depth_raw.shape[1], depth_raw.shape[0])
        if K_raw is None:
            K_raw = scale_intrinsics(self._K_left_raw, self.size, grid)
        D = self._dist_left if dist_raw is None else np.asarray(dist_raw, dtype=np.float64).ravel()
        K_raw = np.asarray(K_raw, np.float64)
        key = (grid, K_raw.tobytes(), D.tobytes())
        cache = self.__dict__.setdefault("_depth_maps", {})
        if key not in cache:  # one map per depth grid: every frame of a sequence shares it
            cache.clear()
            cache[key] = cv2.initUndistortRectifyMap(K_raw, D, self.R1, self.P1, self.size, cv2.CV_32FC1)
        mx, my = cache[key]
        xi = np.rint(mx).astype(np.int64)
        yi = np.rint(my).astype(np.int64)
        inside = (xi >= 0) & (xi < grid[0]) & (yi >= 0) & (yi < grid[1])
        z_raw = np.zeros(self.size[::-1], dtype=np.float64)
        z_raw[inside] = depth_raw[yi[inside], xi[inside]]
        z_raw[~np.isfinite(z_raw) | (z_raw <= 0)] = 0.0
        # Rectified ray of each pixel (z = 1 in the rectified frame) seen from the raw camera: r = R1^T K^-1 u.
        w, h = self.size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        Kinv = np.linalg.inv(self.K_rect)
        rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ Kinv.T
        r_z = rays @ self.R1[:, 2]  # z component of R1^T r: the raw-frame z of the ray with rectified z = 1
        with np.errstate(divide="ignore", invalid="ignore"):
            z_rect = np.where((z_raw > 0) & (r_z > 1e-9), z_raw / r_z, 0.0)
        return z_rect.astype(np.float32)


DEPTH_NEAREST = cv2.INTER_NEAREST_EXACT
"""How depth maps are resized beside their INTER_AREA image: nearest neighbour by pixel centres, as K is moved
(`crop_intrinsics`). Plain INTER_NEAREST takes source pixel floor(u * s), which is (s - 1) / 2 source px (0.375
working px at s = 4) up-left of where the image's pixel u looks; depth must not be blended across edges either."""


def crop_resize(array: np.ndarray, size_hw: tuple[int, int], interpolation: int) -> np.ndarray:
    """Centre-crop an (H, W[, C]) array to the aspect ratio of `size_hw`, then resize to it.

    The same crop for images (INTER_AREA) and their ground-truth depth (`DEPTH_NEAREST`).
    """
    th, tw = size_hw
    h, w = array.shape[:2]
    if h * tw > w * th:  # too tall
        ch = round(w * th / tw)
        array = array[(h - ch) // 2 : (h - ch) // 2 + ch]
    elif h * tw < w * th:
        cw = round(h * tw / th)
        array = array[:, (w - cw) // 2 : (w - cw) // 2 + cw]
    if array.shape[:2] != (th, tw):
        array = cv2.resize(array, (tw, th), interpolation=interpolation)
    return np.ascontiguousarray(array)


def crop_intrinsics(K: np.ndarray, src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """K after `crop_resize` (centre crop to the aspect of dst, then resize), pixel centres at integers."""
    (w, h), (tw, th) = src_wh, dst_wh
    cw, ch = (round(h * tw / th), h) if h * tw < w * th else (w, round(w * th / tw))
    K = np.asarray(K, np.float64).copy()
    K[0, 2] -= (w - cw) // 2
    K[1, 2] -= (h - ch) // 2
    sx, sy = tw / cw, th / ch
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


class FinePairs:
    """Rectifies raw stereo frames at `scale` x the working size onto exactly the working grid's rays.

    Rotations come from the calibration (`Rectifier` at the fine size; they depend on neither size nor alpha), the
    intrinsics are rectify's working `K` scaled by the pixel-centre convention, so fine pixels x*s .. x*s+s-1 look
    around working pixel x (`cv2.stereoRectify` at the fine size alone would place the principal point a few
    hundredths of a pixel differently). Thread-safe: the maps are read-only.

    Attributes:
        size: (s*W, s*H) fine size.
        K: (3, 3) rectified intrinsics at `size`.
        valid: (s*H, s*W) bool, fine left pixels that sample inside the raw image.
    """

    def __init__(self, seq: Sequence, first, K_work: np.ndarray, R1: np.ndarray | None, work_size, scale: int):
        w, h = work_size
        self.size = (w * scale, h * scale)
        self.K = scale_intrinsics(K_work, (w, h), self.size)
        self.where = f"{seq.root} ({seq.id})"
        fine = RectifyParams(width=self.size[0], height=self.size[1])
        if seq.stereo is not None and not seq.rectified:
            cal = seq.stereo
            rig = Rectifier(cal, fine)
            if R1 is not None and not np.allclose(rig.R1, R1, atol=1e-6):
                raise ValueError(f"{self.where}: rectify's R1 differs from the calibration's; rerun rectify")
            native = (int(cal.image_size[0]), int(cal.image_size[1]))
            self.native = native
            maps = []
            for K_raw, dist, R in ((cal.K_left, cal.dist_left, rig.R1), (cal.K_right, cal.dist_right, rig.R2)):
                K_fine_raw = scale_intrinsics(K_raw, native, self.size)
                D = np.asarray(dist, np.float64).ravel()
                mx, my = cv2.initUndistortRectifyMap(K_fine_raw, D, R, self.K, self.size, cv2.CV_32FC1)
                maps.append((mx, my))
            mx, my = maps[0]
            self.valid = (mx >= 0) & (mx <= self.size[0] - 1) & (my >= 0) & (my <= self.size[1] - 1)
            self._maps = [cv2.convertMaps(mx, my, cv2.CV_16SC2) for mx, my in maps]
        elif seq.rectified and first.image_right is not None:
            if (err := seq.rectified_pair_error(first)) is not None:
                raise err
            ih, iw = first.image.shape[:2]
            self.native = (iw, ih)
            self._maps = None  # already rectified: a centre crop and resize, like rectify's
            if not np.allclose(crop_intrinsics(first.K, self.native, work_size), K_work, atol=1e-6):
                raise ValueError(f"{self.where}: rectify's K differs from the sequence's cropped K; rerun rectify")
            self.valid = np.ones(self.size[::-1], bool)
        else:
            raise ValueError(f"{self.where}: stereo_depth scale > 1 needs a stereo sequence, this one is monocular")
        if self.size[0] > self.native[0] or self.size[1] > self.native[1]:
            log.warning(
                "%s: stereo_depth scale %d matches at %dx%d, above the raw %dx%d (upsampled: little gain)",
                self.where, scale, *self.size, *self.native,
            )  # fmt: skip

    def pair(self, frame) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) (s*H, s*W, 3) uint8 rectified fine views of one raw frame."""
        out = []
        for side, img in (("left", frame.image), ("right", frame.image_right)):
            if img is None:
                raise DataError(f"{self.where} frame {frame.index}: stereo frame has no {side} image")
            got = (img.shape[1], img.shape[0])
            if got != self.native:
                raise DataError(f"{self.where} frame {frame.index}: {side} image is {got}, expected {self.native}")
            if self._maps is None:  # already rectified: rectify's centre crop, at the fine size
                out.append(crop_resize(img, self.size[::-1], cv2.INTER_AREA))
                continue
            # Area-resize first, then one remap at the target size: the order rectify uses (no aliasing).
            img = _resize(img, self.size)
            m = self._maps[len(out)]
            img = cv2.remap(img, m[0], m[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            out.append(np.ascontiguousarray(img))
        return out[0], out[1]
