"""The common sequence / frame interface every raw-dataset adapter returns (DESIGN §5).

Conventions (DESIGN §3): lengths in millimetres, OpenCV camera axes (x right, y down, z forward),
poses named by direction (`T_wc` maps camera coordinates to world coordinates), `K` at the resolution
of the image it belongs to, images RGB uint8 (H, W, 3).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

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

    K_left: np.ndarray  # (3, 3)
    dist_left: np.ndarray  # (k,) OpenCV distortion (k1, k2, p1, p2[, k3, ...])
    K_right: np.ndarray  # (3, 3)
    dist_right: np.ndarray  # (k,)
    R: np.ndarray  # (3, 3) left -> right rotation
    T: np.ndarray  # (3,) left -> right translation, mm
    image_size: tuple[int, int]  # (W, H) the calibration belongs to

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))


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
    meta: dict = field(default_factory=dict)
    """Anything dataset-specific worth keeping (split, keyframe id, ...)."""

    def __len__(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def _iter_frames(self) -> Iterator[Frame]:  # pragma: no cover - abstract
        raise NotImplementedError

    def frames(self) -> Iterator[Frame]:
        """Yield every frame in order, decoding lazily."""
        yield from self._iter_frames()

    def files(self) -> list[Path]:
        """Every raw file this sequence reads (for fingerprinting); default: all files under `root`."""
        return sorted(p for p in Path(self.root).rglob("*") if p.is_file())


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


def isolate(build, dataset: str, seq_id: str, root: Path) -> Sequence:
    """`build()` (an adapter's per-sequence constructor), or a `BrokenSequence` carrying its DataError."""
    try:
        return build()
    except DataError as err:
        log.warning("%s: sequence %r is unreadable and will fail when processed: %s", dataset, seq_id, err)
        return BrokenSequence(dataset=dataset, id=seq_id, root=Path(root), error=err)
