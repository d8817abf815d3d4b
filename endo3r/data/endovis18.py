"""EndoVis18 (Robotic Scene Segmentation) adapter: the EndoVis17 stereo frame-folder reader with EndoVis18 defaults.

Layout read, after the challenge description quoted in an mmsegmentation project README ("16 robotic nephrectomy
procedures ... 1280x1024 ... left and right eye camera image as well as the stereo camera calibration parameters")::

    <root>/seq_K/
        left_frames/frameXXX.png     left images (2 Hz)
        right_frames/frameXXX.png    right images, same names
        camera_calibration.txt       `key: values // comment` lines (see `endo3r.data.endovis17`)

Unconfirmed: the folder and file names (`seq_K`, `left_frames`, `right_frames`, `camera_calibration.txt` come from
one third-party loader) and the translation unit of `Extrinsic-T` (taken as mm; checked against
`baseline_range_mm`). No depth, no poses.
"""

from __future__ import annotations

from dataclasses import dataclass

from endo3r.data.endovis17 import EndoVis17Dataset
from endo3r.data.endovis17 import Options as _EndoVis17Options


@dataclass
class Options(_EndoVis17Options):
    """EndoVis18 layout settings (fields as EndoVis17's; the sequence folder glob and the crop differ)."""

    sequence_glob: str = "seq_*"
    """Glob of sequence folders under the root."""
    crop: list[int] | None = None
    """(x, y, w, h) crop applied to both views, or None: EndoVis18 ships the 1280x1024 camera images."""


class EndoVis18Dataset(EndoVis17Dataset):
    """Lists EndoVis18 stereo sequences."""

    name = "endovis18"
    Options = Options
