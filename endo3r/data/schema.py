"""The common sequence / frame interface every raw-dataset adapter returns.

Conventions (the project's): lengths in millimetres, OpenCV camera axes (x right, y down, z forward),
poses named by direction (`T_wc` maps camera coordinates to world coordinates), `K` at the resolution
of the image it belongs to, images RGB uint8 (H, W, 3).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np

log = logging.getLogger(__name__)


class DataError(RuntimeError):
    """Bad raw input: the message names the file (and frame) and what was expected."""


@dataclass(frozen=True)
class StereoCalibration:
    """Calibration of a raw (unrectified) stereo pair, OpenCV conventions.

    A point X_l in left-camera coordinates (mm) is X_r = R @ X_l + T in right-camera coordinates,
    exactly what `cv2.stereoCalibrate` returns and `cv2.stereoRectify` takes.
    """

    K_left: np.ndarray
    """(3, 3) left intrinsics at `image_size`."""
    dist_left: np.ndarray
    """(k,) OpenCV distortion (k1, k2, p1, p2[, k3, ...])."""
    K_right: np.ndarray
    """(3, 3) right intrinsics at `image_size`."""
    dist_right: np.ndarray
    """(k,) OpenCV distortion of the right view."""
    R: np.ndarray
    """(3, 3) left -> right rotation."""
    T: np.ndarray
    """(3,) left -> right translation, mm."""
    image_size: tuple[int, int]
    """(W, H) the calibration belongs to."""

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))


@dataclass(frozen=True)
class OmniCamera:
    """Scaramuzza's omnidirectional camera model (OCamCalib / MATLAB `fisheyeIntrinsics` form), see
    `endo3r.backends.omni` for the exact equations and axis conventions.

    A pixel (x, y) (x = column, y = row, 0-based, pixel centres at integers) maps to the sensor point
    (u, v) = A^-1 (x - cx, y - cy) with A = [[c, d], [e, 1]], and to the ray (u, v, a0 + a1 rho + a2 rho^2 + a3 rho^3 +
    a4 rho^4) with rho = |(u, v)|, in OpenCV camera axes (z forward when a0 > 0).
    """

    width: int
    """Image width (px) the model belongs to."""
    height: int
    """Image height (px)."""
    cx: float
    """Distortion centre, column (px, 0-based)."""
    cy: float
    """Distortion centre, row (px, 0-based)."""
    a0: float
    """Constant term of the polynomial (px); the focal length at the centre. Negative = OCamCalib's backward z."""
    a1: float = 0.0
    """Linear term (0 in MATLAB's and C3VD's form)."""
    a2: float = 0.0
    """Quadratic term (1/px)."""
    a3: float = 0.0
    """Cubic term (1/px^2)."""
    a4: float = 0.0
    """Quartic term (1/px^3)."""
    c: float = 1.0
    """Stretch matrix [[c, d], [e, 1]], entry (0, 0)."""
    d: float = 0.0
    """Stretch matrix entry (0, 1)."""
    e: float = 0.0
    """Stretch matrix entry (1, 0)."""


@dataclass(frozen=True)
class ColmapCamera:
    """A COLMAP camera with lens distortion (OPENCV_FISHEYE, SIMPLE_RADIAL, RADIAL, OPENCV, ...), exactly as COLMAP
    stores it; `endo3r.backends.undistort` evaluates it with pycolmap. COLMAP's pixel convention (centre of the
    top-left pixel at (0.5, 0.5)) applies to `params`; the backend converts to OpenCV's (0, 0)."""

    model: str
    """COLMAP model name (`pycolmap.Camera.model_name`), e.g. OPENCV_FISHEYE."""
    width: int
    """Image width (px) the model belongs to."""
    height: int
    """Image height (px)."""
    params: tuple[float, ...]
    """The model's parameters in COLMAP's order (e.g. fx, fy, cx, cy, k1, k2, k3, k4 for OPENCV_FISHEYE)."""


@dataclass
class Frame:
    """One frame of a sequence; fields a dataset does not have are None."""

    index: int
    """0-based index of the frame inside its sequence."""
    image: np.ndarray
    """Left (or only) image, RGB uint8 (H, W, 3)."""
    image_right: np.ndarray | None = None
    """Right image of a stereo pair, RGB uint8 (H, W, 3)."""
    K: np.ndarray | None = None
    """(3, 3) intrinsics of `image`."""
    depth_gt: np.ndarray | None = None
    """(H, W) float32 z-depth of `image` in mm; 0 where unknown."""
    T_wc: np.ndarray | None = None
    """(4, 4) float64 camera-to-world of the left camera, mm."""
    timestamp: float | None = None
    """Seconds since the start of the sequence."""


@dataclass
class Sequence:
    """A sequence of a raw dataset, read lazily: frames are decoded as they are iterated.

    Adapters subclass this and implement `__len__` and `_iter_frames`; `files()` lists every raw file the
    sequence depends on, so the stage engine can fingerprint it.
    """

    dataset: str
    """Dataset id (`scared`, `hamlyn`, ...)."""
    id: str
    """Sequence id unique inside the dataset, usable as a file name (no '/', no '.')."""
    root: Path
    """Folder of the sequence's raw files."""
    stereo: StereoCalibration | None = None
    """Raw stereo calibration, or None for monocular or already rectified data."""
    rectified: bool = False
    """True when `image`/`image_right` are already rectified (e.g. Hamlyn)."""
    baseline_mm: float | None = None
    """Stereo baseline of a rectified pair (when `rectified`); otherwise derived from `stereo`."""
    fps: float | None = None
    """Frame rate of the recording, when known."""
    omni: OmniCamera | None = None
    """Omnidirectional model of the raw images (C3VD), or None for pinhole data. When set, `Frame.K` is the
    pinhole of the undistorted view (`endo3r.backends.omni.pinhole_view`), which `rectify` resamples the images to."""
    colmap_camera: ColmapCamera | None = None
    """Distorting COLMAP camera of the raw images (Endomapper), or None for pinhole data. When set, `Frame.K` is the
    pinhole of the undistorted view (`endo3r.backends.undistort.colmap_pinhole_view`), which `rectify` resamples the
    images to. At most one of `omni` and `colmap_camera` is set."""
    meta: dict = field(default_factory=dict)
    """Anything dataset-specific worth keeping (split, keyframe id, ...)."""

    def __len__(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def length_slack(self) -> int:
        """How many frames fewer than `len(self)` iteration may yield without that being an error (0: exactly
        `len(self)`); a container's frame count can be an over-statement (`MonoVideoSequence`)."""
        return 0

    def _iter_frames(self) -> Iterator[Frame]:  # pragma: no cover - abstract
        raise NotImplementedError

    def raw_camera(self) -> OmniCamera | ColmapCamera | None:
        """The distorting lens model of the raw images (`omni` or `colmap_camera`); None for pinhole images."""
        if self.omni is not None and self.colmap_camera is not None:
            raise ValueError(f"sequence {self.dataset}/{self.id}: both omni and colmap_camera are set; expected one")
        return self.omni if self.omni is not None else self.colmap_camera

    def frames(self) -> Iterator[Frame]:
        """Yield every frame in order, decoding lazily."""
        yield from self._iter_frames()

    def rectified_pair_error(self, first: Frame) -> DataError | None:
        """What a rectified stereo sequence whose frame 0 is `first` lacks for stereo depth (depth = f B / d needs
        its `K` and `baseline_mm`), naming where they come from; None when it has both or is not a rectified pair."""
        if not self.rectified or first.image_right is None or (first.K is not None and self.baseline_mm):
            return None
        missing = " and ".join(
            what for what, gone in (("K", first.K is None), ("baseline_mm", not self.baseline_mm)) if gone
        )
        return DataError(
            f"{self.root}: rectified stereo sequence {self.id!r} has no {missing} (stereo depth is f * B / d): give "
            f"the calibration file endo3r/data/{self.dataset}.py's docstring names, or set its option "
            f"(datasets.{self.dataset}.source.options.baseline_mm=<mm>, .K=[fx,fy,cx,cy] where the adapter has them)"
        )

    def files(self) -> list[Path]:
        """Every raw file this sequence reads (for fingerprinting); default: all non-hidden files under `root`.

        Dot files (`.DS_Store`, macOS `._*` resource forks) are left out: a file browser rewrites them, which must
        not make cached stages stale.
        """
        root = Path(self.root)
        return sorted(
            p for p in root.rglob("*") if p.is_file() and not any(c.startswith(".") for c in p.relative_to(root).parts)
        )


@dataclass
class BrokenSequence(Sequence):
    """A sequence whose raw files could not even be listed: it still appears (so one bad sequence never hides or
    stops the others), and reading it raises the original error, naming the file."""

    error: DataError | None = None
    """What went wrong while the adapter listed the sequence."""

    def __len__(self) -> int:
        return 0

    def _iter_frames(self) -> Iterator[Frame]:
        raise self.error if self.error is not None else DataError(f"{self.root}: unreadable sequence {self.id!r}")
        yield  # pragma: no cover - makes this a generator


_Built = TypeVar("_Built")


def isolate(build: Callable[[], _Built], dataset: str, seq_id: str, root: Path) -> _Built | BrokenSequence:
    """`build()` (an adapter's per-sequence constructor: one Sequence, or a list of them where one folder gives
    several, as Endomapper's segments), or a `BrokenSequence` carrying its DataError."""
    try:
        return build()
    except DataError as err:
        log.warning("%s: sequence %r is unreadable and will fail when processed: %s", dataset, seq_id, err)
        return BrokenSequence(dataset=dataset, id=seq_id, root=Path(root), error=err)
