"""Cholec80 adapter: 80 monocular cholecystectomy videos, no calibration, no depth or pose GT.

Layout read::

    <root>/videos/videoXX.mp4      one sequence per video (id = file stem), decoded lazily

Frames are commonly used at 1 fps from the 25 fps videos: set `stride: 25`. Phase / tool annotation files
(`videoXX-phase.txt`, `videoXX-tool.txt`) are not read; their names and the 25 fps rate are unconfirmed.
"""

from __future__ import annotations

from dataclasses import dataclass

from endo3r.data._video import MonoVideoDataset, MonoVideoOptions


@dataclass
class Options(MonoVideoOptions):
    """Cholec80 layout settings."""

    video_glob: str = "videos/video*.mp4"
    """Glob (relative to the root) of the videos."""


class Cholec80Dataset(MonoVideoDataset):
    """Lists Cholec80 videos."""

    name = "cholec80"
    Options = Options
