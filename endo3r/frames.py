"""Input frames of an online reconstruction: where they come from and how they are fitted to the model.

`iter_frames` yields RGB uint8 frames from a video file, a folder of images (in natural name order), a capture device
index (`0` = /dev/video0, e.g. an endoscope tower's capture card) or a stream URL (rtsp://, http://, ...), decoding
lazily so a live or arbitrarily long source runs in bounded memory; `source_fps` reads the frame rate such a source
declares; `fit_image` centre-crops and resizes a frame to the model resolution. OpenCV and numpy only (no torch),
so tools that only read frames stay light.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from endo3r.backends.rectify import crop_resize
from endo3r.data._common import is_hidden, natural_key

__all__ = ["IMAGE_SUFFIXES", "STREAM_PREFIXES", "fit_image", "iter_frames", "source_fps"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def fit_image(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Centre-crop to the target aspect ratio, then resize (INTER_AREA) to (H, W); uint8 RGB in and out."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {image.dtype} {image.shape}")
    return crop_resize(image, size_hw, cv2.INTER_AREA)


STREAM_PREFIXES = ("rtsp://", "rtmp://", "http://", "https://", "udp://", "tcp://")


def _iter_capture(cap, name: str) -> Iterator[np.ndarray]:
    if not cap.isOpened():
        raise ValueError(f"{name}: OpenCV cannot open it as a video")
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


def iter_frames(source: str | Path) -> Iterator[np.ndarray]:
    """RGB uint8 frames of a video file, an image folder (natural name order: 2.png before 10.png), a capture device
    index (`0` for /dev/video0, e.g. an endoscope tower's capture card) or a stream URL (rtsp://, http://, ...)."""
    text = str(source)
    if text.isdigit():
        return _iter_capture(cv2.VideoCapture(int(text)), f"capture device {text}")
    if text.startswith(STREAM_PREFIXES):
        return _iter_capture(cv2.VideoCapture(text), text)
    return _iter_path(Path(source))


def source_fps(source: str | Path) -> float | None:
    """Frame rate a video file or stream declares (None for an image folder or when it declares none)."""
    text = str(source)
    if not (text.isdigit() or text.startswith(STREAM_PREFIXES) or Path(source).is_file()):
        return None
    cap = cv2.VideoCapture(int(text) if text.isdigit() else text)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS)) if cap.isOpened() else 0.0
    finally:
        cap.release()
    return fps if np.isfinite(fps) and fps > 0 else None


def _iter_path(source: Path) -> Iterator[np.ndarray]:
    if source.is_dir():
        # Frame order is time: exporters that number frames without zero padding (ffmpeg's %d.png) must not have
        # frame 10 read before frame 2.
        # Dot files (macOS `._0001.png` resource forks beside every frame on exFAT drives) are not frames.
        files = sorted(
            (p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not is_hidden(p)),
            key=lambda p: natural_key(p.name),
        )
        if not files:
            raise ValueError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        for p in files:
            bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"{p}: not a readable image")
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    elif source.is_file():
        yield from _iter_capture(cv2.VideoCapture(str(source)), str(source))
    else:
        raise FileNotFoundError(
            f"input {source} does not exist (expected a video file, a folder of images, a capture device index or "
            "a stream URL)"
        )
