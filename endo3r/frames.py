"""Input frames of an online reconstruction: where they come from and how they are fitted to the model.

`open_frames` opens a video file, a folder of images (in natural name order), a capture device index (`0` =
/dev/video0, e.g. an endoscope tower's capture card) or a stream URL (rtsp://, http://, ...) once, as a `FrameSource`
that yields RGB uint8 frames, decoding lazily so a live or arbitrarily long source runs in bounded memory (every
`stride`-th frame, optionally one `view` of a stereo frame: `select_view`), and tells the frame count and rate the
source declares; `iter_frames`, `frame_count` and `source_fps` each ask it one thing;
`as_rgb_frame` checks a frame fed to the online loop and `fit_image` centre-crops and resizes it to the model
resolution (`upscale_factor`: how much that enlarges it). OpenCV, numpy and (for a folder's image headers) Pillow
only, no torch import, so tools that only read frames stay light.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from endo3r.backends.rectify import crop_resize
from endo3r.data._common import decode_image, is_hidden, natural_key, truncation
from endo3r.data._video import split_side_by_side, split_stacked

logger = logging.getLogger(__name__)

__all__ = [
    "IMAGE_SUFFIXES",
    "SOURCE_KINDS",
    "STREAM_PREFIXES",
    "BIT_DEPTHS",
    "COUNT_SLACK",
    "MAX_UPSCALE",
    "VIEWS",
    "FrameSource",
    "as_rgb_frame",
    "check_stride",
    "crop_kept_fraction",
    "fit_image",
    "frame_count",
    "iter_frames",
    "open_frames",
    "select_view",
    "source_fps",
    "upscale_factor",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

VIEWS = ("full", "top", "bottom", "left", "right")
"""Which part of each frame `open_frames(view=...)` keeps: the whole frame, or one view of a stereo pair stacked top
(left camera) over bottom (SCARED rgb.mp4, StereoMIS) or laid out left | right (a da Vinci side-by-side output)."""

BIT_DEPTHS = (10, 12, 14, 16)
"""Bit depths a 16-bit image may hold (a 12-bit sensor's frames saved as 16-bit PNG use values below 4096)."""

COUNT_SLACK = 2
"""Frames a video container may over-state its count by before a reconstruct warns that the video looks truncated
(a muxer's off-by-one or two). Not the adapters' `count_slack` (default 5, `endo3r.data._video.MonoVideoOptions`):
past that bound a dataset's sequence fails, so it is looser; a reconstruct always goes on with the frames it
decoded, and this bound only decides whether it says so."""

# ANYDEPTH keeps 16-bit pixels 16-bit (IMREAD_COLOR would silently keep the high byte, turning 12-bit data
# near-black); ANYCOLOR keeps 3 channels or 1; unlike IMREAD_UNCHANGED both honour the EXIF orientation.
_READ_FLAGS = cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH
_UNDECODABLE = "not a readable image (corrupt, truncated or another format)"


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


MAX_UPSCALE = 2.0
"""Upscale factor of `fit_image` (crop to resized size, the smaller of the two axes) past which a stream's first
frame is warned about: the network then sees interpolated pixels with none of the detail it was trained on."""


def upscale_factor(input_hw: tuple[int, int], size_hw: tuple[int, int]) -> float:
    """How much `fit_image` enlarges an (H, W) frame: the model size over the centre crop's, on the axis enlarged
    least (below 1: the frame is shrunk)."""
    (h, w), (th, tw) = input_hw, size_hw
    kept = crop_kept_fraction(input_hw, size_hw)
    ch, cw = (h * kept, w) if h * tw > w * th else (h, w * kept)  # the axis crop_kept_fraction cut
    return min(th / ch, tw / cw)


def fit_image(image: np.ndarray, size_hw: tuple[int, int], index: int | None = None) -> np.ndarray:
    """Centre-crop to the target aspect ratio, then resize (INTER_AREA) to (H, W); uint8 RGB in and out.

    The result never shares memory with `image`: a capture loop may refill its buffer while the fitted frame is
    still in use (the online loop keeps it until the next frame, its memory longer). A stream's first frame
    (`index` 0) enlarged more than `MAX_UPSCALE` times is warned about, once per stream rather than per frame.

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
    if index == 0 and (factor := upscale_factor(image.shape[:2], size_hw)) > MAX_UPSCALE:
        (h, w), (th, tw) = image.shape[:2], size_hw
        logger.warning(
            "frame 0: the %dx%d frames are enlarged %.1fx to the model's %dx%d: the network sees interpolated "
            "pixels with no detail beyond the frames' own, so depth and cameras come out coarse; reconstruct the "
            "full-resolution video or images if these are thumbnails",
            w, h, factor, tw, th,
        )  # fmt: skip
    out = crop_resize(image, size_hw, cv2.INTER_AREA)
    return out.copy() if np.shares_memory(out, image) else out


def crop_kept_fraction(input_hw: tuple[int, int], size_hw: tuple[int, int]) -> float:
    """Fraction of an (H, W) frame's area that `fit_image`'s centre crop to the aspect of `size_hw` keeps (0..1]."""
    (h, w), (th, tw) = input_hw, size_hw
    if h * tw > w * th:  # too tall: rows are cut (the same rounding as crop_resize)
        return round(w * th / tw) / h
    if h * tw < w * th:
        return round(h * tw / th) / w
    return 1.0


def select_view(frame: np.ndarray, view: str, name: str = "frame", index: int = 0) -> np.ndarray:
    """The part of an (H, W, 3) frame that `view` (one of `VIEWS`) names: the frame itself for `full`, else one half
    of a stereo pair (top / bottom of a stacked frame, left / right of a side-by-side one); a view, not a copy.

    Raises:
        DataError: a stacked frame of odd height or a side-by-side one of odd width (the seam is not a row / column).
        ValueError: `view` is not one of `VIEWS`.
    """
    if view == "full":
        return frame
    if view in ("top", "bottom"):
        top, bottom = split_stacked(frame, Path(name), index)
        return top if view == "top" else bottom
    if view in ("left", "right"):
        left, right = split_side_by_side(frame, Path(name), index)
        return left if view == "left" else right
    raise ValueError(f"view={view!r}: expected one of {', '.join(VIEWS)}")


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

    Built by `open_frames`. Iterating it (once) yields RGB uint8 (H, W, 3) frames, decoded lazily: every `stride`-th
    frame of the source (the others are skipped undecoded), each cut to its `view`. The errors of an input that
    cannot be read (a missing path, a file OpenCV cannot open, a folder without images, an unreadable image) come
    from that iteration, at the frame concerned, so a caller can open the input, ask its fps, and still fail where
    the frames are read. A capture (video file, device, stream) is released when its frames run out, by `close()`,
    or on leaving a `with` block; a folder's file list is read once, when it is opened.

    A folder's 16-bit images are scaled to 8 bits by one bit depth, the smallest of `BIT_DEPTHS` that holds the
    largest value of the first 16-bit frame read and of the folder's first, middle and last images (a 12-bit
    sensor's frames fill 0..4095, not 0..65535; a dark first frame alone would understate it), logged once as
    `bit_depth`. A video that ends more than `COUNT_SLACK` frames before the count its container declares is warned
    about (truncated?).

    Attributes:
        source: the input as given (`str(source)`), for messages in the caller's terms.
        name: the input as the frame errors name it (the path, the URL, or `capture device N`).
        kind: one of `SOURCE_KINDS`.
        view: which part of each frame is yielded (one of `VIEWS`).
        stride: every `stride`-th source frame is yielded (frame i of the iteration is source frame i * stride).
        frames_read: source frames consumed so far (decoded or skipped by the stride).
        frames_declared: `source_count` as it stood when the iteration began (None before, or where unknown), still
            known after the capture is released: with `frames_read`, what a run's metadata records.
        ended: True once the source ran out (not when the caller stopped early).
        bit_depth: the bit depth a folder's 16-bit images were scaled by; None until one is read.
    """

    def __init__(
        self,
        source: str,
        name: str,
        kind: str,
        capture=None,
        files: list[Path] | None = None,
        view: str = "full",
        stride: int = 1,
    ) -> None:
        self.source = source
        self.name = name
        self.kind = kind
        self.view = view
        self.stride = stride
        self._capture = capture
        self._files = files
        self._declared: dict[int, float] = {}
        self._released = False
        self._iterated = False
        self.frames_read = 0
        self.frames_declared: int | None = None
        self.ended = False
        self.bit_depth: int | None = None
        self._clip_warned = False
        self._complete: set[Path] = set()  # folder files `open_error` found complete: not checked again when read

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
    def source_count(self) -> int | None:
        """Frames of the source before the stride: a folder's images, or the count a video file's container declares
        (a container may over-state it); None where `count` is None."""
        if self._files is not None:
            return len(self._files)
        if self.kind != "video":
            return None
        n = int(self._declared_value(cv2.CAP_PROP_FRAME_COUNT, "frame count"))
        return n if n > 0 else None

    @property
    def count(self) -> int | None:
        """How many frames the iteration should yield (after the stride): from a folder's images, or from the count a
        video file's container declares (a container may over-state it: for a progress bar); None for a device, a
        stream, a missing path, a video OpenCV cannot open or a container that leaves the count out."""
        n = self.source_count
        return None if n is None else -(-n // self.stride)

    @property
    def fps(self) -> float | None:
        """Frame rate a video file, device or stream declares (of the source, before the stride); None for a
        folder, a missing path, or none declared."""
        if self._capture is None:
            return None
        fps = self._declared_value(cv2.CAP_PROP_FPS, "frame rate")
        return fps if np.isfinite(fps) and fps > 0 else None

    def frame_file(self, index: int) -> Path | None:
        """The image file of the iteration's frame `index` (a folder); None for any other source."""
        if self._files is None or not 0 <= index * self.stride < len(self._files):
            return None
        return self._files[index * self.stride]

    def describe(self, index: int) -> str:
        """Frame `index` of the iteration in the input's terms: its file (folders) or its frame number in the
        video (with the source frame number when `stride` skips frames), for error messages."""
        path = self.frame_file(index)
        if path is not None:
            return f"{path.name} (frame {index})"
        return f"frame {index}" + (f" (source frame {index * self.stride})" if self.stride > 1 else "")

    def size_error(self, index: int, hw: tuple[int, int], first_hw: tuple[int, int]) -> str:
        """The message for frame `index`, of size `hw`, in an input whose frame 0 is `first_hw` (both (H, W) as
        decoded, after `view`): which files, and why a file may decode at another size than it is stored at."""
        (h, w), (h0, w0) = hw, first_hw
        notes = [note for i in (index, 0) if (note := self._orientation_note(i))]
        odd, first = self.frame_file(index), self.frame_file(0)
        if odd is not None and first is not None and _is_numbered(first.name) and not _is_numbered(odd.name):
            notes.append(f"{odd.name} is not numbered like the frames: a thumbnail or stray image? move it out")
        fix = "split the folder into one per size" if self.kind == "folder" else "cut the video there"
        return (
            f"{self.source}: {self.describe(index)} is {w}x{h}, {self.describe(0)} {w0}x{h0}"
            + "".join(f" ({n})" for n in notes)
            + "; the frames of one video or image folder must share a size (another size is another camera: "
            f"{fix}, or resize the frames)"
        )

    def _orientation_note(self, index: int) -> str | None:
        # the decoder turns an image by its EXIF orientation tag (a phone or camera that was held rotated), so a
        # file may decode transposed; said from the header, no pixels decoded
        path = self.frame_file(index)
        header = _header(path) if path is not None else None
        if header is None or header[1] not in _TRANSPOSING:
            return None
        (h, w), _ = header
        return f"{path.name} is stored {w}x{h}; its EXIF orientation tag rotates it to {h}x{w}"

    def open_error(self, max_frames: int | None = None, min_frames: int = 2) -> Exception | None:
        """What reading, or a reconstruction of what it reads, would fail with (a path that does not exist, a
        capture OpenCV cannot open; a folder without images, or keeping fewer than `min_frames` of them, a
        reconstruction's 2 by default; among the first `max_frames` images kept by the stride, a file that is no
        image, a truncated one, or the first whose size differs from the first image's), or None; lets a command
        refuse the input before slow work such as loading a model.

        A folder's sizes are read from each file's header (Pillow reads no pixels), turned by its EXIF orientation
        tag as the decoder turns it, so no image is decoded but one whose header Pillow cannot parse: decoded, a
        broken header (a PNG's IHDR failing its checksum) is refused here, not at its frame after every frame before
        it ran, and a header only Pillow is strict about gives the decoded size. Images not numbered among numbered
        ones (a `zzz.png` thumbnail beside `frame_0.png` ..) are warned about here: natural name order reads them as
        frames wherever their names sort."""
        if self._capture is not None:
            if self._capture.isOpened():
                return None
            if self.kind == "device":
                return ValueError(
                    f"{self.name}: cannot be opened (no camera at that index, e.g. /dev/video{self.source} on Linux, "
                    "or another program holds it)"
                )
            if self.kind == "stream":
                return ValueError(f"{self.name}: cannot be opened (check the URL and that the stream is live)")
            return ValueError(f"{self.name}: OpenCV cannot open it as a video")
        if self._files is not None:
            if not self._files:
                return ValueError(f"{self.name}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
            kept = self._files[:: self.stride][:max_frames]  # the files a run will read, no others
            if len(kept) < min_frames:  # before the model loads, not after it has run the one frame
                # the wording of the Reconstructor's own error, raised where the frames ran out
                if len(kept) == len(self._files):
                    why = f"the folder holds {len(kept)}: {', '.join(p.name for p in kept[:3])}"
                else:
                    limits = f"stride={self.stride}" + (f", max_frames={max_frames}" if max_frames else "")
                    why = f"{limits} kept {len(kept)} of its {len(self._files)} frames"
                return ValueError(f"{self.name}: needs at least {min_frames} frames to reconstruct ({why})")
            # OpenCV reads only each file's signature here (microseconds): a file that is not an image at all would
            # otherwise fail the run at its frame, after every frame before it ran (a truncated one of another format
            # failed at its frame; a truncated PNG or JPEG too, found from the file's last bytes, see `truncation`;
            # one of another size, after the frames before it were reconstructed, from its header)
            first_hw = None
            for index, path in enumerate(kept):
                if not cv2.haveImageReader(str(path)):
                    return ValueError(f"{path}: {_unreadable(path)}; move it out of the folder {self.name}")
                if (why := truncation(path)) is not None:
                    return ValueError(f"{path}: {why}; copy it again, or move it out of the folder {self.name}")
                self._complete.add(path)
                hw = _shown_hw(path)
                if hw is None:
                    # Pillow cannot parse the header: a broken one (a patched IHDR fails its checksum, which the
                    # decoder refuses too) or one Pillow alone is strict about; the decoder says which, now rather
                    # than at its frame
                    hw = _decoded_hw(path)
                    if hw is None:
                        return self._undecodable(path, index)
                if index == 0:
                    first_hw = hw
                elif hw != first_hw:
                    return ValueError(self.size_error(index, hw, first_hw))
            self._warn_unnumbered(kept)
            return None
        return FileNotFoundError(
            f"input {self.name} does not exist (expected a video file, a folder of images, a capture device index "
            "or a stream URL)"
        )

    def _undecodable(self, path: Path, index: int) -> ValueError:
        return ValueError(
            f"{path} (frame {index}): {_UNDECODABLE}; copy it again, or move it out of the folder {self.name}"
        )

    def _warn_unnumbered(self, files: list[Path]) -> None:
        numbered = [p for p in files if _is_numbered(p.name)]
        strays = [(i, p) for i, p in enumerate(files) if not _is_numbered(p.name)]
        if numbered and strays:
            shown = ", ".join(f"{p.name} (read as frame {i})" for i, p in strays[:3])
            more = f" and {len(strays) - 3} more" if len(strays) > 3 else ""
            logger.warning(
                "%s: %s%s not numbered like the other frames (%s ..): natural name order puts an image wherever its "
                "name sorts; a thumbnail or stray image? move it out of the folder",
                self.name, shown, more, numbered[0].name,
            )  # fmt: skip

    def __iter__(self) -> Iterator[np.ndarray]:
        if self._iterated:
            # a second pass would silently yield nothing (a capture reads forward only)
            raise ValueError(f"{self.name}: its frames were read already; open it again (open_frames) to reread")
        self._iterated = True
        return self._read()

    def _read(self) -> Iterator[np.ndarray]:
        if self._capture is not None:
            yield from self._read_capture()
        elif self._files is not None:
            if not self._files:
                raise self.open_error()
            self.frames_declared = len(self._files)
            for j in range(0, len(self._files), self.stride):
                image = self._read_image(self._files[j], j // self.stride)
                self.frames_read = j + 1
                yield select_view(image, self.view, str(self._files[j]), j // self.stride)
            self.frames_read, self.ended = len(self._files), True
        else:
            raise self.open_error()

    def _read_capture(self) -> Iterator[np.ndarray]:
        try:
            if not self._capture.isOpened():
                raise self.open_error()
            declared = self.frames_declared = self.source_count  # now: gone once the capture is released
            while True:
                if self.frames_read % self.stride:  # demuxed, not decoded: a stride of 25 costs little more
                    ok, bgr = self._capture.grab(), None
                else:
                    ok, bgr = self._capture.read()
                    ok = ok and bgr is not None
                if not ok:
                    break
                index = self.frames_read // self.stride
                self.frames_read += 1
                if bgr is not None:
                    yield select_view(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.view, self.name, index)
            self.ended = True
            if declared is not None and self.frames_read < declared - COUNT_SLACK:
                logger.warning(
                    "%s: decoded %d of the %d frames its container declares: the file may be truncated (a copy or "
                    "recording cut short); the reconstruction covers the frames decoded",
                    self.name, self.frames_read, declared,
                )  # fmt: skip
        finally:
            self.close()

    def _read_image(self, path: Path, index: int) -> np.ndarray:
        """One folder image as RGB uint8 (grey replicated, alpha dropped, 16-bit scaled by the detected depth)."""
        # a truncated JPEG decodes, its missing rows filled grey (checked once: open_error may have done it); the
        # file is read once, for the check and the decoder both
        try:
            data = path.read_bytes()
        except OSError as err:
            raise ValueError(f"{path} (frame {index}): cannot read the file ({err})") from err
        if path not in self._complete and (why := truncation(path, data)) is not None:
            raise ValueError(f"{path} (frame {index}): {why}")
        raw = decode_image(data, _READ_FLAGS)
        if raw is None:
            raise ValueError(f"{path} (frame {index}): {_UNDECODABLE}")
        if raw.dtype == np.uint16:
            raw = self._to_8bit(raw, path)
        elif raw.dtype != np.uint8:
            raise ValueError(
                f"{path} (frame {index}): {raw.dtype} pixels; expected an 8- or 16-bit integer image (convert it)"
            )
        if raw.ndim == 2 or raw.shape[2] == 1:
            return cv2.cvtColor(raw, cv2.COLOR_GRAY2RGB)
        return cv2.cvtColor(raw, cv2.COLOR_BGRA2RGB if raw.shape[2] == 4 else cv2.COLOR_BGR2RGB)

    def _to_8bit(self, raw: np.ndarray, path: Path) -> np.ndarray:
        peak = int(raw.max())
        if self.bit_depth is None:  # once: one depth for the whole folder, so every frame gets the same scale
            peaks = self._sample_peaks(path, peak)
            folder_peak = max(peaks.values())
            self.bit_depth = next(b for b in BIT_DEPTHS if folder_peak < 1 << b)
            logger.info(
                "%s: 16-bit images holding %d-bit data (maximum %d over %s); scaling 0..%d to 0..255",
                self.name, self.bit_depth, folder_peak, ", ".join(f"{n}: {v}" for n, v in peaks.items()),
                (1 << self.bit_depth) - 1,
            )  # fmt: skip
        top = (1 << self.bit_depth) - 1
        if peak > top and not self._clip_warned:
            self._clip_warned = True
            logger.warning(
                "%s: %s has values up to %d, beyond the %d-bit range detected on the folder's sampled 16-bit images; "
                "they clip to 255", self.name, path.name, peak, self.bit_depth,
            )  # fmt: skip
        return cv2.convertScaleAbs(raw, alpha=255.0 / top)  # rounds and saturates to uint8

    def _sample_peaks(self, path: Path, peak: int) -> dict[str, int]:
        """The maxima of `path` (the first 16-bit frame read, `peak`) and of the folder's first, middle and last
        images where they are 16-bit: one dark frame (the scope not yet inside, the light off) must not set the
        bit depth of the whole folder. A sample that cannot be read is left out (its own frame fails if read)."""
        peaks = {path.name: peak}
        files = self._files or []
        for sample in dict.fromkeys(files[i] for i in (0, len(files) // 2, len(files) - 1) if files):
            if sample.name in peaks:
                continue
            image = cv2.imread(str(sample), cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH)
            if image is not None and image.dtype == np.uint16:
                peaks[sample.name] = int(image.max())
        return peaks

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


def _is_numbered(name: str) -> bool:
    return any(c.isdigit() for c in Path(name).stem)


# EXIF orientations 5-8 turn the image a quarter (or mirror it across a diagonal): it decodes W and H swapped
_TRANSPOSING = frozenset({5, 6, 7, 8})


def _header(path: Path) -> tuple[tuple[int, int], int | None] | None:
    """((H, W) as stored, EXIF orientation tag or None) from an image file's header only (Pillow parses the header
    and decodes nothing until asked); None for a file Pillow cannot parse (`open_error` decodes it instead)."""
    from PIL import Image  # here: only the folder scan needs it

    try:
        with Image.open(path) as image:
            w, h = image.size
            # not `getexif()`: for a PNG without an eXIf chunk before its pixels it decodes the whole image to
            # look after them, and it falls back to an XMP orientation, which OpenCV's decoder does not apply
            if (raw := image.info.get("exif")) is not None:
                exif = Image.Exif()
                exif.load(raw)
                orientation = exif.get(0x0112)
            else:
                orientation = getattr(image, "tag_v2", {}).get(0x0112)  # a TIFF's own tags hold it
    # OSError: no format Pillow knows (UnidentifiedImageError is one); SyntaxError: a header Pillow finds broken;
    # DecompressionBombError: a header stating more pixels than Pillow opens (OpenCV may still read it)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
        return None
    return (h, w), orientation


def _shown_hw(path: Path) -> tuple[int, int] | None:
    """(H, W) the decoder gives the image `path` (cv2.imread and imdecode turn it by its EXIF orientation), from
    its header alone; None where Pillow cannot parse the header."""
    if (header := _header(path)) is None:
        return None
    (h, w), orientation = header
    return (w, h) if orientation in _TRANSPOSING else (h, w)


def _decoded_hw(path: Path) -> tuple[int, int] | None:
    """(H, W) of the image `path` decoded as a run reads it; None where it does not decode."""
    try:
        raw = decode_image(path.read_bytes(), _READ_FLAGS)
    except OSError:
        return None
    return None if raw is None else raw.shape[:2]


def _unreadable(path: Path) -> str:
    """Why a folder entry OpenCV finds no image reader for is no image, in the words that say what to fix."""
    if not path.exists():
        return f"a dangling link (to {path.readlink()}, which does not exist)" if path.is_symlink() else "gone"
    if path.is_dir():
        return "is a folder, not an image"
    try:
        if path.stat().st_size == 0:
            return "is empty (0 bytes: a copy or download cut short?)"
    except OSError as err:
        return f"cannot be read ({err})"
    return "not a readable image (its first bytes are no image format OpenCV reads)"


def check_stride(stride, what: str = "stride") -> int:
    """`stride` as an int >= 1; ValueError naming `what` otherwise."""
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
        raise ValueError(f"{what}={stride!r}: expected an integer >= 1 (keep every stride-th frame; 1 = all)")
    return int(stride)


def _video_capture(target: int | str) -> cv2.VideoCapture:
    """`cv2.VideoCapture(target)` with OpenCV's warnings held back while it opens: an absent camera makes every
    backend it tries print one ("can't open camera by index", "should be configured with libavdevice"), where
    `FrameSource.open_error` says in one line what to check."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(target)
    finally:
        cv2.utils.logging.setLogLevel(level)


def open_frames(source: str | Path, view: str = "full", stride: int = 1) -> FrameSource:
    """Open a video file, an image folder (natural name order: 2.png before 10.png), a capture device index (`0` for
    /dev/video0, e.g. an endoscope tower's capture card) or a stream URL (rtsp://, http://, ...) once.

    A file or stream gets one `cv2.VideoCapture`, for its frames, its declared count and fps; a folder is listed
    once, for its frames and its count. Nothing is decoded here, and errors of an unreadable input are raised by
    the iteration (see `FrameSource`).

    Args:
        source: the input; a string of digits is a device index.
        view: the part of each frame to yield (`VIEWS`): `full`, or one view of a stereo pair stacked (`top`,
            `bottom`) or side by side (`left`, `right`), cut before anything else sees the frame.
        stride: yield every `stride`-th frame (1 = all); the others are skipped without decoding them.

    Returns:
        The opened `FrameSource`; use it in a `with` block (or `close()` it) unless its frames are read to the end.

    Raises:
        ValueError: `view` not one of `VIEWS`, or `stride` not an integer >= 1.
    """
    if view not in VIEWS:
        raise ValueError(f"view={view!r}: expected one of {', '.join(VIEWS)}")
    stride = check_stride(stride)
    text, kind = str(source), _source_kind(source)
    opts = {"view": view, "stride": stride}
    if kind == "device":
        return FrameSource(text, f"capture device {text}", kind, capture=_video_capture(int(text)), **opts)
    if kind == "stream":
        return FrameSource(text, text, kind, capture=_video_capture(text), **opts)
    path = Path(source)
    if kind == "video":
        return FrameSource(text, str(path), kind, capture=_video_capture(str(path)), **opts)
    if kind == "folder":
        return FrameSource(text, str(path), kind, files=_image_files(path), **opts)
    return FrameSource(text, str(path), kind, **opts)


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
