"""Input frames of an online reconstruction: where they come from and how they are fitted to the model.

`open_frames` opens a video file, a folder of images (in natural name order), a capture device index (`0` =
/dev/video0, e.g. an endoscope tower's capture card) or a stream URL (rtsp://, http://, ...) once, as a `FrameSource`
that yields RGB uint8 frames, decoding lazily so a live or arbitrarily long source runs in bounded memory, and tells
the frame count and rate the source declares; `iter_frames`, `frame_count` and `source_fps` each ask it one thing;
`as_rgb_frame` checks a frame fed to the online loop and `fit_image` centre-crops and resizes it to the model
resolution. OpenCV and numpy only (no torch import), so tools that only read frames stay light.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from endo3r.backends.rectify import crop_resize
from endo3r.data._common import is_hidden, natural_key

__all__ = [
    "IMAGE_SUFFIXES",
    "SOURCE_KINDS",
    "STREAM_PREFIXES",
    "FrameSource",
    "as_rgb_frame",
    "fit_image",
    "frame_count",
    "iter_frames",
    "open_frames",
    "source_fps",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _frame_name(index: int | None) -> str:
    return "frame" if index is None else f"frame {index}"


def _conversion_hint(shape: tuple[int, ...], dtype: np.dtype) -> str:
    """How to turn a frame of this shape / dtype into RGB uint8, for the error message."""
    if len(shape) == 2 or (len(shape) == 3 and shape[2] == 1):
        return "a grey image: replicate it to 3 channels, e.g. np.repeat(img.reshape(h, w, 1), 3, axis=2)"
    if len(shape) == 3 and shape[2] == 4:
        return "4 channels (RGBA / BGRA): drop the alpha: img[..., :3] (RGBA), cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)"
    if len(shape) == 3 and shape[0] in (1, 3) and shape[2] not in (1, 3, 4):
        return "channels first (C, H, W): move them last, e.g. img.transpose(1, 2, 0) (torch: img.permute(1, 2, 0))"
    if len(shape) == 3 and shape[2] == 3 and np.issubdtype(dtype, np.floating):
        return "a float image: scale 0..1 to 0..255 and round, e.g. np.clip(img * 255, 0, 255).round().astype(np.uint8)"
    if len(shape) == 3 and shape[2] == 3 and dtype == np.uint16:
        return "a 16-bit image: keep the high byte, e.g. (img >> 8).astype(np.uint8), or rescale its own range"
    return "convert it to 8-bit RGB (H, W, 3)"


def as_rgb_frame(image, index: int | None = None) -> np.ndarray:
    """Check one input frame and return it as an (H, W, 3) uint8 numpy array (no copy where none is needed).

    Accepts a numpy array or a torch tensor (on any device) of shape (H, W, 3) and dtype uint8, in RGB order.
    Nothing else is converted silently: the channel order cannot be told from the pixels (OpenCV's `VideoCapture`
    and `imread` give BGR; convert with `cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)` first), and grey, RGBA, 16-bit or
    float frames each have more than one right conversion.

    Args:
        image: (H, W, 3) uint8 RGB frame, numpy or torch.
        index: the frame's stream index, named in the error.

    Returns:
        (H, W, 3) uint8 numpy array (a view of `image` where possible).

    Raises:
        ValueError: any other type, shape or dtype, or an empty frame, naming the frame and how to convert it.
    """
    name = _frame_name(index)
    if type(image).__module__.startswith("torch"):  # duck-typed: this module stays free of a torch import
        if getattr(image, "ndim", None) == 3 and image.shape[-1] == 3 and str(image.dtype) == "torch.uint8":
            image = image.detach().cpu().numpy()
        else:
            hint = _conversion_hint(tuple(image.shape), np.dtype("float32" if image.is_floating_point() else "int64"))
            raise ValueError(
                f"{name}: expected an RGB uint8 image (H, W, 3), got a torch tensor {image.dtype} "
                f"{tuple(image.shape)}; {hint}"
            )
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name}: expected an RGB uint8 image (H, W, 3) as a numpy array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(
            f"{name}: expected an RGB uint8 image (H, W, 3), got {image.dtype} {image.shape}; "
            f"{_conversion_hint(image.shape, image.dtype)}"
        )
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"{name}: expected an RGB uint8 image (H, W, 3), got an empty image {image.shape}")
    return image


def fit_image(image: np.ndarray, size_hw: tuple[int, int], index: int | None = None) -> np.ndarray:
    """Centre-crop to the target aspect ratio, then resize (INTER_AREA) to (H, W); uint8 RGB in and out.

    The result never shares memory with `image`: a capture loop may refill its buffer while the fitted frame is
    still in use (the online loop keeps it until the next frame, its memory longer).

    Args:
        image: (H, W, 3) uint8 RGB, numpy or torch (see `as_rgb_frame`).
        size_hw: target (H, W).
        index: the frame's stream index, named in errors.

    Returns:
        (H, W, 3) uint8 RGB, C-contiguous, owning its data.

    Raises:
        ValueError: not an (H, W, 3) uint8 image (see `as_rgb_frame`).
    """
    image = as_rgb_frame(image, index)
    out = crop_resize(image, size_hw, cv2.INTER_AREA)
    return out.copy() if np.shares_memory(out, image) else out


STREAM_PREFIXES = ("rtsp://", "rtmp://", "http://", "https://", "udp://", "tcp://")

SOURCE_KINDS = ("device", "stream", "video", "folder", "missing")
"""What `open_frames` takes an input for; `missing` is a path that is neither a file nor a folder."""


def _source_kind(source: str | Path) -> str:
    text = str(source)
    if text.isdigit():
        return "device"
    if text.startswith(STREAM_PREFIXES):
        return "stream"
    path = Path(source)
    if path.is_dir():
        return "folder"
    return "video" if path.is_file() else "missing"


class FrameSource:
    """An input opened once: its frames, and the frame count and rate it declares.

    Built by `open_frames`. Iterating it (once) yields RGB uint8 (H, W, 3) frames, decoded lazily; the errors of an
    input that cannot be read (a missing path, a file OpenCV cannot open, a folder without images, an unreadable
    image) come from that iteration, at its first frame, so a caller can open the input, ask its fps, and still fail
    where the frames are read. A capture (video file, device, stream) is released when its frames run out, by
    `close()`, or on leaving a `with` block; a folder's file list is read once, when it is opened.

    Attributes:
        source: the input as given (`str(source)`), for messages in the caller's terms.
        name: the input as the frame errors name it (the path, the URL, or `capture device N`).
        kind: one of `SOURCE_KINDS`.
    """

    def __init__(self, source: str, name: str, kind: str, capture=None, files: list[Path] | None = None) -> None:
        self.source = source
        self.name = name
        self.kind = kind
        self._capture = capture
        self._files = files
        self._declared: dict[int, float] = {}
        self._released = False
        self._iterated = False

    def _declared_value(self, prop: int, what: str) -> float:
        # Read on first use rather than at opening: a caller that only wants the frames never asks the capture for
        # properties, and a device answers them only once it is open.
        if prop not in self._declared:
            if self._released:
                raise ValueError(
                    f"{self.name}: its {what} was asked after the capture was released (frames read to the end, or "
                    "close()); ask for it before reading the frames"
                )
            cap = self._capture
            self._declared[prop] = float(cap.get(prop)) if cap.isOpened() else 0.0
        return self._declared[prop]

    @property
    def count(self) -> int | None:
        """How many frames the iteration should yield: a folder's images, or the count a video file's container
        declares (a container may over-state it: for a progress bar); None for a device, a stream, a missing path,
        a video OpenCV cannot open or a container that leaves the count out."""
        if self._files is not None:
            return len(self._files)
        if self.kind != "video":
            return None
        n = int(self._declared_value(cv2.CAP_PROP_FRAME_COUNT, "frame count"))
        return n if n > 0 else None

    @property
    def fps(self) -> float | None:
        """Frame rate a video file, device or stream declares; None for a folder, a missing path, or none declared."""
        if self._capture is None:
            return None
        fps = self._declared_value(cv2.CAP_PROP_FPS, "frame rate")
        return fps if np.isfinite(fps) and fps > 0 else None

    def __iter__(self) -> Iterator[np.ndarray]:
        if self._iterated:
            # a second pass would silently yield nothing (a capture reads forward only)
            raise ValueError(f"{self.name}: its frames were read already; open it again (open_frames) to reread")
        self._iterated = True
        return self._read()

    def _read(self) -> Iterator[np.ndarray]:
        if self._capture is not None:
            try:
                if not self._capture.isOpened():
                    raise ValueError(f"{self.name}: OpenCV cannot open it as a video")
                while True:
                    ok, bgr = self._capture.read()
                    if not ok:
                        break
                    yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            finally:
                self.close()
        elif self._files is not None:
            if not self._files:
                raise ValueError(f"{self.name}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
            for p in self._files:
                bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise ValueError(f"{p}: not a readable image")
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        else:
            raise FileNotFoundError(
                f"input {self.name} does not exist (expected a video file, a folder of images, a capture device index "
                "or a stream URL)"
            )

    def close(self) -> None:
        """Release the capture (idempotent; nothing to do for a folder)."""
        if self._capture is not None and not self._released:
            self._released = True
            self._capture.release()

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FrameSource({self.name!r}, kind={self.kind!r})"


def open_frames(source: str | Path) -> FrameSource:
    """Open a video file, an image folder (natural name order: 2.png before 10.png), a capture device index (`0` for
    /dev/video0, e.g. an endoscope tower's capture card) or a stream URL (rtsp://, http://, ...) once.

    A file or stream gets one `cv2.VideoCapture`, for its frames, its declared count and fps; a folder is listed
    once, for its frames and its count. Nothing is decoded here, and errors of an unreadable input are raised by
    the iteration (see `FrameSource`).

    Args:
        source: the input; a string of digits is a device index.

    Returns:
        The opened `FrameSource`; use it in a `with` block (or `close()` it) unless its frames are read to the end.
    """
    text, kind = str(source), _source_kind(source)
    if kind == "device":
        return FrameSource(text, f"capture device {text}", kind, capture=cv2.VideoCapture(int(text)))
    if kind == "stream":
        return FrameSource(text, text, kind, capture=cv2.VideoCapture(text))
    path = Path(source)
    if kind == "video":
        return FrameSource(text, str(path), kind, capture=cv2.VideoCapture(str(path)))
    if kind == "folder":
        return FrameSource(text, str(path), kind, files=_image_files(path))
    return FrameSource(text, str(path), kind)


def iter_frames(source: str | Path) -> Iterator[np.ndarray]:
    """RGB uint8 frames of a video file, an image folder (natural name order: 2.png before 10.png), a capture device
    index (`0` for /dev/video0, e.g. an endoscope tower's capture card) or a stream URL (rtsp://, http://, ...):
    `iter(open_frames(source))`."""
    return iter(open_frames(source))


def source_fps(source: str | Path) -> float | None:
    """Frame rate a video file or stream declares (None for an image folder or when it declares none)."""
    if _source_kind(source) in ("folder", "missing"):  # nothing to open: a folder is not even listed
        return None
    with open_frames(source) as opened:
        return opened.fps


def frame_count(source: str | Path) -> int | None:
    """How many frames `iter_frames(source)` should yield: an image folder's images, or the count a video file's
    container declares (for a progress bar: a container may over-state it); None for devices, streams, a count
    the container leaves out, or a path that is neither."""
    if _source_kind(source) in ("device", "stream"):  # a live source has no length: not worth opening a camera
        return None
    with open_frames(source) as opened:
        return opened.count


def _image_files(folder: Path) -> list[Path]:
    # Frame order is time: exporters that number frames without zero padding (ffmpeg's %d.png) must not have
    # frame 10 read before frame 2.
    # Dot files (macOS `._0001.png` resource forks beside every frame on exFAT drives) are not frames.
    return sorted(
        (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not is_hidden(p)),
        key=lambda p: natural_key(p.name),
    )
