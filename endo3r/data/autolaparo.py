"""AutoLaparo adapter (Task 1: 21 laparoscopic hysterectomy videos), no calibration, no GT (Task 1 README).

Layout read::

    <root>/videos/*.mp4            one sequence per video (id = file stem), decoded lazily

Unconfirmed: the folder and file names of the release (`videos/` and the stems are assumptions; set
`video_glob`). Phase annotations (1 fps .txt) are not read; use `stride` to sample frames.
"""

from __future__ import annotations

from dataclasses import dataclass

from endo3r.data._video import MonoVideoDataset, MonoVideoOptions


@dataclass
class Options(MonoVideoOptions):
    """AutoLaparo layout settings."""

    video_glob: str = "videos/*.mp4"
    """Glob (relative to the root) of the videos."""


class AutoLaparoDataset(MonoVideoDataset):
    """Lists AutoLaparo videos."""

    name = "autolaparo"
    Options = Options
