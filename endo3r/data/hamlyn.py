"""Hamlyn adapter: the rectified release by Recasens et al. (Endo-Depth-and-Motion README).

The image and depth folder names are those EndoDAC's `datasets/hamlyn_dataset.py` reads.

Layout read (one sequence per `rectifiedNN` folder)::

    <root>/rectifiedNN/
        image01/<stem>.jpg     left, rectified, RGB uint8 (stem = an integer frame number)
        image02/<stem>.jpg     right, rectified
        depth01/<stem>.png     uint16 depth of the left view in mm, 0 = unknown, saturates at 300 mm (optional
                               folder: a sequence without it warns and has no GT depth)
        intrinsics.txt         whitespace matrix, the top-left 3x3 is K (np.loadtxt, as EDaM reads it); data.md
                               lists it for the tracking layout only: without it, give K as the `K` option
        extrinsics.txt         optional 3x4 [R|T] left -> right in mm; only |T| (the baseline) is used

A sequence unpacked one level deeper, `rectifiedNN/rectifiedNN/image01/...`, is read from the inner folder.

The pair is already rectified, so `Sequence.stereo` is None, `rectified` is True and `baseline_mm` comes from
`extrinsics.txt` or, without it, the `baseline_mm` option (None: unknown); either must lie in `baseline_range_mm`
(1 .. 30 mm by default, so a value in metres is an error). No poses (T_wc is None). Depth >= `max_valid_mm`
(300 mm: the release's saturation value, which EDaM's evaluation ignores) becomes 0 = unknown.

Unconfirmed: file-name zero-padding (frames are ordered by the integer in the stem, whatever the padding);
whether the release's `extrinsics.txt` exists per sequence and what it holds; native image sizes. The
tracking layout (`color/`, `depth/`) is the same data: set `left_dir: color`, `depth_dir: depth`, `right_dir: ''`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from endo3r.data._common import (
    StereoBaselineOptions,
    baseline_option_key,
    check_baseline_mm,
    check_baseline_range,
    glob_visible,
    is_hidden,
    parse_options,
    pinhole_K,
    read_image_rgb,
    require_file,
    safe_id,
    sorted_by_number,
)
from endo3r.data.schema import DataError, Frame, Sequence, isolate

log = logging.getLogger(__name__)


@dataclass
class Options(StereoBaselineOptions):
    """Hamlyn layout settings (defaults: the depth-evaluation layout of the rectified release)."""

    sequence_glob: str = "rectified*"
    """Glob of sequence folders under the root."""
    left_dir: str = "image01"
    """Folder of left images inside a sequence."""
    right_dir: str = "image02"
    """Folder of right images; empty string = monocular use (no right image)."""
    depth_dir: str = "depth01"
    """Folder of uint16 mm depth PNGs of the left view; a sequence without it has no GT depth (with a warning);
    empty string = read no depth (no warning)."""
    image_ext: str = ".jpg"
    """Suffix of image files (case-insensitive)."""
    depth_ext: str = ".png"
    """Suffix of depth files."""
    intrinsics: str = "intrinsics.txt"
    """Intrinsics file inside the sequence folder."""
    K: list[float] | None = None
    """(fx, fy, cx, cy) in pixels of the images; overrides the intrinsics file (for sequences that have none)."""
    extrinsics: str = "extrinsics.txt"
    """Optional [R|T] file inside the sequence folder (for the baseline)."""
    baseline_mm: float | None = None
    """Baseline to report when the sequence has no extrinsics file (None = unknown)."""
    sequences: list[str] = field(default_factory=list)
    """Only these sequence ids (folder names); empty = all."""
    max_valid_mm: float = 300.0
    """Depth values >= this (mm) become 0 (unknown): the release's depth saturates at 300 mm (EDaM README), so a
    300 mm pixel means "300 mm or farther", and EDaM's evaluation ignores depths above 300 mm."""


@dataclass
class HamlynSequence(Sequence):
    """One rectified Hamlyn sequence read from image folders."""

    left: list[Path] = field(default_factory=list)
    """Left image per frame."""
    right: list[Path] | None = None
    """Right image per frame, or None."""
    depth: list[Path] | None = None
    """Depth PNG per frame, or None."""
    K: np.ndarray = field(default_factory=lambda: np.eye(3))
    """(3, 3) rectified intrinsics."""
    max_valid_mm: float = 300.0
    """Depths >= this (mm) are saturated and become 0 (unknown)."""

    def __len__(self) -> int:
        return len(self.left)

    def _iter_frames(self) -> Iterator[Frame]:
        for i, path in enumerate(self.left):
            image = read_image_rgb(path, i)
            right = read_image_rgb(self.right[i], i) if self.right is not None else None
            if right is not None and right.shape != image.shape:
                raise DataError(
                    f"{self.right[i]} (frame {i}): right image {right.shape} differs from left {image.shape}"
                )
            depth = None
            if self.depth is not None:
                raw = cv2.imread(str(self.depth[i]), cv2.IMREAD_UNCHANGED)
                if raw is None:
                    raise DataError(f"{self.depth[i]} (frame {i}): cannot read depth PNG (expected uint16 mm)")
                if raw.dtype != np.uint16 or raw.ndim != 2:
                    raise DataError(
                        f"{self.depth[i]} (frame {i}): depth is {raw.dtype} {raw.shape}, "
                        "expected single-channel uint16 mm"
                    )
                if raw.shape != image.shape[:2]:
                    raise DataError(
                        f"{self.depth[i]} (frame {i}): depth {raw.shape} differs from image {image.shape[:2]}"
                    )
                depth = raw.astype(np.float32)
                # Saturated pixels say "this far or farther": not a depth to supervise or score with.
                depth[depth >= self.max_valid_mm] = 0.0
            yield Frame(index=i, image=image, image_right=right, K=self.K.copy(), depth_gt=depth)


def _load_matrix(path: Path, min_shape: tuple[int, int]) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise DataError(f"{path}: malformed matrix file ({err}); expected whitespace-separated numbers") from err
    if m.shape[0] < min_shape[0] or m.shape[1] < min_shape[1] or not np.all(np.isfinite(m)):
        raise DataError(
            f"{path}: matrix of shape {m.shape}, expected at least {min_shape[0]}x{min_shape[1]} finite numbers"
        )
    return m


class HamlynDataset:
    """Lists rectified Hamlyn sequences under a root folder."""

    name = "hamlyn"
    Options = Options

    def __init__(self, root: Path, options: dict | None = None) -> None:
        """Args: root: folder holding `rectifiedNN/`. options: `Options` fields."""
        self.root = Path(root)
        self.options = parse_options(Options, options, self.name)
        if not self.options.max_valid_mm > 0:
            raise ValueError(f"hamlyn.options.max_valid_mm: expected > 0, got {self.options.max_valid_mm}")
        # checked when the dataset is opened, not per sequence: a bad option is a configuration error, not a sequence's
        self.option_K = None if self.options.K is None else pinhole_K(self.options.K, f"{self.name}.options.K")
        # checked once here; every sequence's baseline is compared with the parsed (min, max)
        self.baseline_range = check_baseline_range(self.options.baseline_range_mm, baseline_option_key(self.name))

    def sequences(self) -> list[HamlynSequence]:
        """Every sequence folder, sorted by name."""
        if not self.root.is_dir():
            raise DataError(f"{self.root}: missing Hamlyn root folder")
        folders = sorted(glob_visible(self.root, self.options.sequence_glob, kind="dir"))
        if self.options.sequences:
            folders = [p for p in folders if p.name in self.options.sequences]
        if not folders:
            raise DataError(f"{self.root}: no sequence folders match {self.options.sequence_glob!r}")
        return [isolate(lambda p=p: self._sequence(p), self.name, safe_id(p.name), p) for p in folders]

    def _sequence(self, folder: Path) -> HamlynSequence:
        o = self.options
        # an archive unpacked into its own folder gives rectifiedNN/rectifiedNN/ (EndoDAC maps one to the other)
        nested = folder / folder.name
        seq = nested if not (folder / o.left_dir).is_dir() and (nested / o.left_dir).is_dir() else folder
        left_dir = seq / o.left_dir
        if not left_dir.is_dir():
            hint = ""
            if (seq / "color").is_dir() and o.left_dir != "color":  # the same data in EDaM's tracking layout
                hint = "; this is the tracking layout (color/, depth/): set source.options left_dir=color, "
                hint += "depth_dir=depth, right_dir=''"
            raise DataError(f"{left_dir}: missing left image folder{hint}")
        # Dot files (macOS `._0001.jpg` resource forks) share the suffix but are not images.
        ext = o.image_ext.lower()
        left = sorted_by_number(
            [p for p in left_dir.iterdir() if p.is_file() and not is_hidden(p) and p.suffix.lower() == ext]
        )
        if not left:
            raise DataError(f"{left_dir}: no *{o.image_ext} images")
        right = None
        if o.right_dir:
            right = [require_file(seq / o.right_dir / p.name, f"right image for {p.name}") for p in left]
        depth = None
        if o.depth_dir and (seq / o.depth_dir).is_dir():
            depth = [require_file(seq / o.depth_dir / (p.stem + o.depth_ext), f"depth for {p.name}") for p in left]
        elif o.depth_dir:
            # allowed (a release without GT), but said: an evaluation would otherwise score nothing without a word
            log.warning(
                "%s: no such folder: sequence %r has no ground-truth depth (nothing to score depth against); if the "
                "release names its depth folder otherwise, set source.options.depth_dir (evaluate: "
                "source_options.depth_dir=<name>), or depth_dir='' to read none without this warning",
                seq / o.depth_dir, safe_id(seq.name),
            )  # fmt: skip
        if self.option_K is not None:
            K = self.option_K.copy()
        elif not (seq / o.intrinsics).is_file():
            raise DataError(
                f"{seq / o.intrinsics}: missing intrinsics file (3x3 K); set source.options.K=[fx,fy,cx,cy] (pixels of "
                "these images) or source.options.intrinsics to the file's name"
            )
        else:
            K = _load_matrix(seq / o.intrinsics, (3, 3))[:3, :3]
            if K[2, 2] == 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise DataError(f"{seq / o.intrinsics}: not an intrinsics matrix: {K.tolist()}")
        baseline = o.baseline_mm
        where = f"{seq}: option hamlyn.options.baseline_mm"
        if (seq / o.extrinsics).is_file():
            ext = _load_matrix(seq / o.extrinsics, (3, 4))
            baseline = float(np.linalg.norm(ext[:3, 3]))
            where = seq / o.extrinsics
        if baseline is not None:
            check_baseline_mm(baseline, where, baseline_option_key(self.name), self.baseline_range)
        return HamlynSequence(
            dataset=self.name,
            id=safe_id(seq.name),
            root=seq,
            rectified=True,
            baseline_mm=baseline,
            meta={"has_depth": depth is not None},
            left=left,
            right=right,
            depth=depth,
            K=K,
            max_valid_mm=o.max_valid_mm,
        )
