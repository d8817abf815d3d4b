"""Lazy video reading and writing with OpenCV, plus the monocular-video adapter shared by Cholec80 and AutoLaparo.

A video is decoded frame by frame as it is iterated (never loaded whole). A video that cannot be opened, or
that stops decoding before the frame count its sequence needs, raises `DataError` naming the file and frame.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endo3r.data._common import glob_visible, parse_options, safe_id
from endo3r.data.schema import DataError, Frame, Sequence, isolate

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video."""

    n_frames: int
    """Frame count from the container (-1 when it does not say)."""
    fps: float | None
    """Frames per second, None when unknown."""
    width: int
    """Frame width in pixels."""
    height: int
    """Frame height in pixels."""


def _open(path: Path) -> cv2.VideoCapture:
    if not Path(path).is_file():
        raise DataError(f"{path}: missing video file")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise DataError(f"{path}: cannot open video (truncated, corrupt or unsupported codec)")
    return cap


def video_info(path: Path) -> VideoInfo:
    """Read the frame count, fps and frame size of a video without decoding it."""
    cap = _open(path)
    try:
        n = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
    return VideoInfo(n_frames=n if n > 0 else -1, fps=fps if fps > 0 else None, width=w, height=h)


def count_frames(path: Path) -> int:
    """Count a video's frames by demuxing it to the end (`grab`, no colour conversion): for containers that do not
    state a count (streams recorded without an index). Costs one pass over the file."""
    cap = _open(path)
    try:
        n = 0
        while cap.grab():
            n += 1
    finally:
        cap.release()
    return n


def check_frame_count(
    path: Path, info: VideoInfo, expected: int, what: str, longer: str = "error", counting: str = ""
) -> None:
    """DataError when the container's frame count is known and differs from `expected` (`what` counts them).

    Args:
        longer: "error": a longer video is refused too; "warn": a longer video is read up to its first `expected`
            frames, with a warning naming how many are dropped (StereoMIS, whose frames past the last pose have
            none), and only a shorter one is refused.
        counting: what `expected` counts, named after the number ("poses"); "" names nothing.
    """
    if longer not in ("error", "warn"):
        raise ValueError(f"check_frame_count: longer must be 'error' or 'warn', got {longer!r}")
    n = info.n_frames
    if n < 0 or n == expected:
        return
    count = f"{expected} {counting}" if counting else str(expected)
    if longer == "warn" and n > expected:
        log.warning(
            "%s: video has %d frames, %s has %s; the %d frame(s) past the first %d are dropped",
            path,
            n,
            what,
            count,
            n - expected,
            expected,
        )
        return
    why = (
        "them to match"
        if longer == "error"
        else f"at least {expected} frames (the frames of a longer video past the first {expected} are dropped)"
    )
    raise DataError(f"{path}: video has {n} frames but {what} has {count}; expected {why}")


def iter_video(path: Path, n_frames: int | None = None, stride: int = 1, short_ok: int = 0) -> Iterator[np.ndarray]:
    """Decode a video lazily, yielding RGB uint8 frames (H, W, 3).

    Args:
        path: video file.
        n_frames: how many frames (counting every source frame, before striding) the video must have;
            decoding stops there. None: read until the video ends.
        stride: yield every `stride`-th frame (skipped frames are grabbed, not converted).
        short_ok: a video that ends at most this many frames before `n_frames` just ends there, with a warning
            (containers can over-state their frame count by a frame or two); further short is truncation.

    Raises:
        DataError: the video cannot be opened, or stops decoding before `n_frames - short_ok` (names the frame).
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    cap = _open(path)
    try:
        index = 0
        while n_frames is None or index < n_frames:
            if index % stride:
                ok = cap.grab()
                frame = None
            else:
                ok, frame = cap.read()
            if not ok or (index % stride == 0 and frame is None):
                if n_frames is None:
                    return
                if index >= n_frames - short_ok:
                    log.warning(
                        "%s: the container states %d frames but decoding ends after %d; using those",
                        path,
                        n_frames,
                        index,
                    )
                    return
                raise DataError(
                    f"{path}: frame {index}: cannot decode (video truncated or corrupt; expected {n_frames} frames)"
                )
            if frame is not None:
                if frame.ndim != 3 or frame.shape[2] != 3:
                    raise DataError(f"{path}: frame {index}: expected a 3-channel colour frame, got {frame.shape}")
                yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        cap.release()


def split_stacked(frame: np.ndarray, path: Path, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Split a stereo frame stacked top (left) over bottom (right) into its two views."""
    h = frame.shape[0]
    if h % 2:
        raise DataError(f"{path}: frame {index}: stacked stereo frame has odd height {h}; expected top/bottom halves")
    return frame[: h // 2], frame[h // 2 :]


def split_side_by_side(frame: np.ndarray, path: Path, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Split a stereo frame laid out left view | right view (a da Vinci tower's side-by-side output) into its two
    views."""
    w = frame.shape[1]
    if w % 2:
        raise DataError(
            f"{path}: frame {index}: side-by-side stereo frame has odd width {w}; expected left/right halves"
        )
    return frame[:, : w // 2], frame[:, w // 2 :]


def write_video(path: Path, frames: Iterable[np.ndarray], fps: float) -> Path:
    """Write RGB uint8 frames (all the same even size) to an mp4 file with the mp4v codec (lossy).

    Returns:
        `path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    try:
        for i, frame in enumerate(frames):
            h, w = frame.shape[:2]
            if writer is None:
                if h % 2 or w % 2:
                    raise ValueError(f"{path}: mp4 needs even frame sizes, got {w}x{h}")
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
                if not writer.isOpened():
                    raise OSError(f"{path}: cv2.VideoWriter (mp4v) could not be opened")
                size = (h, w)
            elif (h, w) != size:
                raise ValueError(f"{path}: frame {i} is {w}x{h}, expected {size[1]}x{size[0]}")
            writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
    finally:
        if writer is not None:
            writer.release()
    if writer is None:
        raise ValueError(f"{path}: no frames to write")
    return path


# --- monocular video datasets (Cholec80, AutoLaparo): one mp4 per sequence, no calibration, no GT -----------


@dataclass
class MonoVideoOptions:
    """Layout settings of a folder of monocular surgical videos."""

    video_glob: str = "videos/*.mp4"
    """Glob (relative to the dataset root) matching one video file per sequence."""
    stride: int = 1
    """Keep every `stride`-th frame (e.g. 25 for 1 fps from 25 fps video)."""
    count_slack: int = 5
    """A video that decodes at most this many frames fewer than its container states ends where decoding ends
    (warned) instead of failing its sequence; no GT is aligned to these frames, so nothing shifts."""


@dataclass
class MonoVideoSequence(Sequence):
    """One monocular video, decoded lazily; no K, depth or poses."""

    video: Path = Path()
    """The video file."""
    n_source_frames: int = 0
    """Frames in the video before striding; -1 when the container states none (counted on first `len()`, decoded
    to the end)."""
    stride: int = 1
    """Every `stride`-th source frame is a frame of this sequence."""
    count_slack: int = 0
    """Source frames the container may over-state (`MonoVideoOptions.count_slack`)."""

    def __len__(self) -> int:  # the container's count: an upper bound by at most count_slack source frames
        if self.n_source_frames < 0:
            # Counted here, not when the dataset is listed: listing (status, planning) stays cheap, and only what
            # needs the length (progress totals, check-data) pays the pass over the file.
            log.info("%s: the container states no frame count; counting its frames", self.video)
            self.n_source_frames = count_frames(self.video)
            self.count_slack = 0  # counted by the same demuxer that decodes: exact
        return (self.n_source_frames + self.stride - 1) // self.stride

    @property
    def length_slack(self) -> int:
        return -(-self.count_slack // self.stride)  # source frames -> frames of this sequence, rounded up

    def _iter_frames(self) -> Iterator[Frame]:
        n = self.n_source_frames if self.n_source_frames >= 0 else None  # unknown: to the end
        frames = iter_video(self.video, n, self.stride, short_ok=self.count_slack)
        for i, image in enumerate(frames):
            ts = i * self.stride / self.fps if self.fps else None
            yield Frame(index=i, image=image, timestamp=ts)

    def files(self) -> list[Path]:
        return [self.video]


class MonoVideoDataset:
    """Adapter base for datasets that are a folder of plain monocular videos; subclasses set the defaults."""

    name = "mono"
    Options = MonoVideoOptions

    def __init__(self, root: Path, options: dict | None = None) -> None:
        """Args: root: dataset root folder. options: `Options` fields (see the dataset's yaml)."""
        self.root = Path(root)
        self.options = parse_options(self.Options, options, self.name)
        if self.options.stride < 1:
            raise ValueError(f"{self.name}.options.stride: expected >= 1, got {self.options.stride}")
        if self.options.count_slack < 0:
            raise ValueError(f"{self.name}.options.count_slack: expected >= 0, got {self.options.count_slack}")

    def sequences(self) -> list[MonoVideoSequence]:
        """One sequence per video matching `video_glob` (hidden files skipped), sorted by file name.

        A video that cannot be opened becomes a sequence that raises its DataError when read, so one corrupt file
        neither hides nor stops the others. Two videos of one file stem (a recursive glob over two copies) are
        refused: both would be the same sequence id.
        """
        if not self.root.is_dir():
            raise DataError(f"{self.root}: missing {self.name} dataset root folder")
        videos = sorted(glob_visible(self.root, self.options.video_glob, kind="file"))
        if not videos:
            raise DataError(f"{self.root}: no videos match {self.options.video_glob!r} ({self.name})")
        seen: dict[str, Path] = {}
        for video in videos:
            if video.stem in seen:
                raise DataError(
                    f"{seen[video.stem]} and {video}: both give sequence id {video.stem!r}; keep one copy, or "
                    f"narrow datasets.{self.name}.source.options.video_glob (now {self.options.video_glob!r})"
                )
            seen[video.stem] = video
        return [
            isolate(lambda v=video: self._sequence(v), self.name, safe_id(video.stem), video.parent) for video in videos
        ]

    def _sequence(self, video: Path) -> MonoVideoSequence:
        info = video_info(video)
        return MonoVideoSequence(
            dataset=self.name,
            id=safe_id(video.stem),
            root=video.parent,
            fps=info.fps,
            video=video,
            n_source_frames=info.n_frames,
            stride=self.options.stride,
            count_slack=self.options.count_slack,
            meta={"video": video.name, "source_fps": info.fps},
        )
