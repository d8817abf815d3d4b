"""Fixed per-dataset crops of the raw frames that published depth protocols apply before the network sees them.

A crop set (the `DepthProtocol.input_crop` field) maps a dataset (adapter id) to a rule; the rule says which
sequences it crops and the pixel boxes of the image and of the GT depth. Boxes are numpy slices of the frame as
the raw release stores it, so a crop only applies to adapter frames (`frame_source=raw`): the `rectify` stage's frames
are resampled to the working size (and, for C3VD, from the omnidirectional lens to a pinhole view), where the
release's pixel boxes mean nothing.

`endodac` (EndoDAC `datasets/hamlyn_dataset.py`, `datasets/c3vd_dataset.py`, see notes/data.md §1.2, §1.3):

- Hamlyn, sequences whose number (the digits ending the `rectifiedNN` folder name) is > 13: image PIL box
  (180, 0, 590, 288) = rows 0:288, columns 180:590; depth [:, 180:590] (every row). The two agree only on 288-row
  frames, which the box implies; other heights are refused rather than scored on mismatched fields of view.
  Native Hamlyn frame sizes are not confirmed anywhere we read.
- C3VD, every sequence: image PIL box (200, 180, 1150, 900) and depth [180:900, 200:1150] (the same window, rows
  180:900, columns 200:1150) of the raw omnidirectional 1350x1080 frames. Uncertain: only that loader states it
  (no paper text); which C3VD release / resolution EndoDAC's files were is not stated (the box implies at least
  1150x900, consistent with the 1350x1080 release); its depth is read as channel 0 of `cv2.imread(p, 3)` (the same
  values as the single channel our adapter reads).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass

import numpy as np

from endo3r.data.schema import DataError

logger = logging.getLogger(__name__)

__all__ = ["CropDoesNotFit", "InputCrop", "CropRule", "INPUT_CROPS", "CROP_SETS", "sequence_number", "input_crop_for"]


class CropDoesNotFit(DataError):
    """A frame that an input crop does not fit (`InputCrop.apply`): a failure of the protocols with that crop alone,
    not of the sequence (the evaluation still scores its other protocols)."""


@dataclass(frozen=True)
class InputCrop:
    """Row/column windows of a raw frame's image and GT depth, numpy slice bounds (end exclusive)."""

    image_rows: tuple[int, int]
    """Rows [start, stop) of the image kept."""
    image_cols: tuple[int, int]
    """Columns [start, stop) of the image kept."""
    depth_rows: tuple[int, int] | None
    """Rows [start, stop) of the GT depth kept; None = every row."""
    depth_cols: tuple[int, int]
    """Columns [start, stop) of the GT depth kept."""
    exact_height: int | None = None
    """Frames must have exactly this many rows (where the image and depth boxes only agree at that height)."""

    def describe(self) -> dict:
        """JSON-friendly record of the boxes (for summary.json)."""
        return {
            "image_rows": list(self.image_rows),
            "image_cols": list(self.image_cols),
            "depth_rows": None if self.depth_rows is None else list(self.depth_rows),
            "depth_cols": list(self.depth_cols),
        }

    def apply(self, image: np.ndarray, depth: np.ndarray | None, where: str) -> tuple[np.ndarray, np.ndarray | None]:
        """Crop one frame.

        Args:
            image: (H, W, 3) RGB uint8 raw frame.
            depth: (H, W) GT depth of it, or None.
            where: names the frame in errors (file / sequence / index).

        Returns:
            (cropped image, cropped depth or None), views of the inputs.

        Raises:
            CropDoesNotFit: the frame is too small for the boxes (or not the height they need).
        """
        h, w = image.shape[:2]
        if self.exact_height is not None and h != self.exact_height:
            raise CropDoesNotFit(
                f"{where}: image is {h}x{w} (HxW); this crop needs {self.exact_height}-row frames (its image box "
                f"stops at row {self.image_rows[1]} while the depth keeps every row)"
            )
        if h < self.image_rows[1] or w < self.image_cols[1]:
            raise CropDoesNotFit(
                f"{where}: image is {h}x{w} (HxW), smaller than the crop's rows {self.image_rows} / "
                f"columns {self.image_cols}"
            )
        image = image[slice(*self.image_rows), slice(*self.image_cols)]
        if depth is not None:
            dh, dw = depth.shape[:2]
            rows = self.depth_rows if self.depth_rows is not None else (0, dh)
            if dh < rows[1] or dw < self.depth_cols[1]:
                raise CropDoesNotFit(
                    f"{where}: depth is {dh}x{dw} (HxW), smaller than the crop's rows {rows} / columns "
                    f"{self.depth_cols}"
                )
            depth = depth[slice(*rows), slice(*self.depth_cols)]
        return image, depth


@dataclass(frozen=True)
class CropRule:
    """Which sequences of a dataset a crop applies to."""

    crop: InputCrop
    """The boxes."""
    min_sequence_number: int | None = None
    """Crop only sequences whose id ends in a number greater than this; None = every sequence."""


INPUT_CROPS: dict[str, dict[str, CropRule]] = {
    "endodac": {
        "hamlyn": CropRule(
            InputCrop(
                image_rows=(0, 288), image_cols=(180, 590), depth_rows=None, depth_cols=(180, 590), exact_height=288
            ),
            min_sequence_number=13,
        ),
        "c3vd": CropRule(
            InputCrop(image_rows=(180, 900), image_cols=(200, 1150), depth_rows=(180, 900), depth_cols=(200, 1150))
        ),
    },
}
"""Crop set -> dataset (adapter id) -> rule; see the module docstring for sources and doubts."""

CROP_SETS = ("none", *INPUT_CROPS)
"""Valid values of `DepthProtocol.input_crop`."""


def sequence_number(sequence_id: str) -> int:
    """The number ending a sequence id (`rectified14` -> 14), as EndoDAC reads it from the folder name.

    Raises:
        DataError: the id does not end in digits.
    """
    m = re.search(r"(\d+)$", sequence_id)
    if m is None:
        raise DataError(f"sequence {sequence_id!r}: expected a folder name ending in its number (rectifiedNN)")
    return int(m.group(1))


def input_crop_for(crop_set: str, dataset: str, sequence_id: str) -> InputCrop | None:
    """The crop `crop_set` applies to one sequence of `dataset`, or None where it crops nothing.

    Args:
        crop_set: one of `CROP_SETS`.
        dataset: adapter id of the raw frames (`Sequence.dataset`).
        sequence_id: the sequence's id.

    Raises:
        ValueError: unknown crop set.
        DataError: a rule keyed on sequence numbers meets an id without one.
    """
    if crop_set not in CROP_SETS:
        raise ValueError(f"DepthProtocol.input_crop: expected one of {CROP_SETS}, got {crop_set!r}")
    rule = INPUT_CROPS.get(crop_set, {}).get(dataset)
    if rule is None:
        return None
    if rule.min_sequence_number is not None and sequence_number(sequence_id) <= rule.min_sequence_number:
        return None
    return rule.crop
