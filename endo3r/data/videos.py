"""`videos` adapter: any folder of your own monocular surgical videos (no calibration, no depth or pose GT).

Layout read::

    <root>/**/<name>.<mp4|avi|mov|mkv|mpg>    one sequence per video, any depth of sub-folders, decoded lazily

The sequence id is the video's path relative to the root without its suffix, made file-name safe
(`a/case1.mp4` -> `a_case1`, `b/case1.mp4` -> `b_case1`), so videos of the same name in different folders stay
apart. Hidden files and folders (`.DS_Store`, macOS `._*` forks, `.git/`) are skipped; the globs match the file
suffix case-insensitively by default (recorders write `.MP4` as often as `.mp4`). Two videos whose ids coincide
(`a/b_c.mp4` and `a_b/c.mp4`, or `x.mp4` beside `x.avi`) are a `DataError` naming both files; `exclude_globs`
leaves files out (one of those, or a corrupt video, which otherwise fails its own sequence when it is prepared).

Frames, like Cholec80's and AutoLaparo's (`endo3r.data._video.MonoVideoDataset`, which this reuses): RGB only,
`K`, `depth_gt` and `T_wc` are None; a video that cannot be opened fails its own sequence only.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path

from endo3r.data._common import glob_visible, natural_key, safe_id
from endo3r.data._video import MonoVideoDataset, MonoVideoSequence
from endo3r.data.schema import DataError, Sequence, isolate

log = logging.getLogger(__name__)
_ANNOUNCED: set[tuple[str, str, int]] = set()
"""(dataset, root, count) already logged by `sequences` in this process."""

VIDEO_SUFFIXES = ("mp4", "avi", "mov", "mkv", "mpg")
"""Container suffixes matched by the default `video_globs`."""


def _default_globs() -> list[str]:
    return [f"**/*.{suffix}" for suffix in VIDEO_SUFFIXES]


@dataclass
class Options:
    """Layout settings of a folder of monocular videos."""

    video_globs: list[str] = field(default_factory=_default_globs)
    """Globs (relative to the root; `**` recurses) of the video files; a file matched by several counts once."""
    exclude_globs: list[str] = field(default_factory=list)
    """Globs (relative to the root) of files to leave out, e.g. a corrupt video: `[or2/bad.mov]`."""
    ignore_case: bool = True
    """Match the globs' letters case-insensitively (`*.mp4` also finds `CASE1.MP4`)."""
    stride: int = 1
    """Keep every `stride`-th frame (e.g. 25 for 1 fps from 25 fps video)."""
    count_slack: int = 5
    """A video that decodes at most this many frames fewer than its container states ends where decoding ends
    (warned) instead of failing its sequence (as `MonoVideoOptions.count_slack`)."""


def case_insensitive_glob(pattern: str) -> str:
    """Rewrite a glob so every letter matches either case (`*.mp4` -> `*.[mM][pP]4`).

    An existing `[...]` class gets the other case of its letters and ranges added; a class that is never closed
    is taken literally, as fnmatch does.
    """
    out: list[str] = []
    i = 0
    while i < len(pattern):
        c = pattern[i]
        if c == "[":
            start = i + 1
            start += pattern[start : start + 1] == "!"
            start += pattern[start : start + 1] == "]"  # a ']' first in the class is a member, not its end
            end = pattern.find("]", start)
            if end < 0:
                out.append("[[]")  # fnmatch reads an unclosed '[' as the character itself
                i += 1
                continue
            body = pattern[i + 1 : end]
            negate = body[:1] == "!"
            chars = body[1:] if negate else body
            # The other case of every member and range (a-z -> A-Z); ']' and edge '-' are members already, and
            # leaving them out keeps the joined text from closing the class or forming a range across the seam.
            extra = chars.swapcase().replace("]", "").strip("-")
            if chars.endswith("-"):
                chars, extra = chars[:-1], extra + "-"
            out.append("[" + ("!" if negate else "") + chars + extra + "]")
            i = end + 1
            continue
        out.append(f"[{c.lower()}{c.upper()}]" if c.isalpha() and c.lower() != c.upper() else c)
        i += 1
    return "".join(out)


def video_id(video: Path, root: Path) -> str:
    """Sequence id of `video` under `root`: its relative path without the suffix, file-name safe."""
    rel = video.relative_to(root)
    return safe_id(*rel.parent.parts, rel.stem)


class VideosDataset(MonoVideoDataset):
    """Lists every video under a root folder, recursively, one sequence each."""

    name = "videos"
    Options = Options

    def __init__(self, root: Path, options: dict | None = None) -> None:
        """Args: root: the folder holding the videos (any depth). options: `Options` fields."""
        super().__init__(root, options)
        if not self.options.video_globs:
            raise ValueError(
                f"datasets.{self.name}.source.options.video_globs: expected at least one glob, got an empty list"
            )

    def find_videos(self) -> list[Path]:
        """Every visible file matching any of `video_globs` and none of `exclude_globs`, once each, in natural order
        of the relative path."""
        o = self.options

        def matches(patterns: list[str]) -> set[Path]:
            out: set[Path] = set()
            for pattern in patterns:
                glob = case_insensitive_glob(pattern) if o.ignore_case else pattern
                out.update(glob_visible(self.root, glob, kind="file"))
            return out

        found = matches(o.video_globs) - matches(o.exclude_globs)
        return sorted(found, key=lambda p: natural_key(p.relative_to(self.root).as_posix()))

    def sequences(self) -> list[Sequence]:
        """One sequence per video (see the module docstring for ids); an unreadable video fails alone when read.

        Raises:
            DataError: the root is missing, no video matches, or two videos map to the same sequence id.
        """
        if not self.root.is_dir():
            raise DataError(f"{self.root}: missing {self.name} dataset root folder (expected a folder of videos)")
        videos = self.find_videos()
        if not videos:
            raise DataError(
                f"{self.root}: no videos match {list(self.options.video_globs)} "
                f"(datasets.{self.name}.source.options.video_globs)"
            )
        by_id: dict[str, Path] = {}
        for video in videos:
            seq_id = video_id(video, self.root)
            if seq_id in by_id:
                raise DataError(
                    f"{by_id[seq_id]} and {video}: both give sequence id {seq_id!r}; rename one, or leave one out "
                    f"with datasets.{self.name}.source.options.exclude_globs"
                )
            by_id[seq_id] = video
        announced = (self.name, str(self.root), len(by_id))
        if announced not in _ANNOUNCED:  # once per process: gc and status list the same folder for every mix
            _ANNOUNCED.add(announced)
            log.info("%s: %d videos under %s", self.name, len(by_id), self.root)
        return [isolate(lambda v=v, s=s: self._sequence_as(v, s), self.name, s, v.parent) for s, v in by_id.items()]

    def _sequence_as(self, video: Path, seq_id: str) -> MonoVideoSequence:
        seq = self._sequence(video)  # the base reads the container's count, fps and size
        rel = video.relative_to(self.root).as_posix()
        return dataclasses.replace(seq, id=seq_id, meta={**seq.meta, "video": rel})
