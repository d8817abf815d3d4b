"""Synthetic-set adapter: the `.npz` clips that `python -m endo3r.data.synthetic --layout npz` writes.

Layout read::

    <root>/*.npz      one sequence per file (id = file stem); `np.savez` of every `SyntheticClip` field
                      (left, right, depth, T_wc, K, flow_fwd, occlusion, dynamic, timestamps, fps) plus the raw
                      stereo calibration arrays K_left, dist_left, K_right, dist_right, R, T (mm);
                      optional `rectified` (bool) and `image_size` (W, H), as `synthetic.save_npz` writes

Everything is ground truth: raw stereo pair, `K`, `depth_gt` (mm, 0 where the surface is not hit), `T_wc`,
timestamps. An `.npz` member is decompressed whole on first access (the format has no per-frame access),
so a sequence holds its arrays in memory while it is iterated; synthetic clips are small. Extra members
(flow, occlusion, dynamic masks) are available through `SyntheticNpzSequence.array(name)`.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endo3r.data._common import check_rigid, parse_options, safe_id
from endo3r.data.schema import DataError, Frame, Sequence, StereoCalibration

REQUIRED = (
    "left",
    "right",
    "depth",
    "T_wc",
    "K",
    "timestamps",
    "fps",
    "K_left",
    "dist_left",
    "K_right",
    "dist_right",
    "R",
    "T",
)


@dataclass
class Options:
    """Synthetic npz layout settings."""

    glob: str = "*.npz"
    """Glob (relative to the root) of clip files."""
    sequences: list[str] = field(default_factory=list)
    """Only these sequence ids (file stems); empty = all."""


def _load(path: Path) -> np.lib.npyio.NpzFile:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise DataError(f"{path}: cannot read npz ({err})") from err


@dataclass
class SyntheticNpzSequence(Sequence):
    """One synthetic clip stored as an npz file."""

    path: Path = Path()
    """The npz file."""
    n_frames: int = 0
    """Frames in the clip."""

    def __len__(self) -> int:
        return self.n_frames

    def array(self, name: str) -> np.ndarray:
        """Load one member of the npz (e.g. `flow_fwd`, `occlusion`, `dynamic`)."""
        with _load(self.path) as z:
            if name not in z.files:
                raise DataError(f"{self.path}: no member {name!r} (has {sorted(z.files)})")
            return z[name]

    def _iter_frames(self) -> Iterator[Frame]:
        with _load(self.path) as z:
            left, right, depth = z["left"], z["right"], z["depth"]
            T_wc, K, ts = z["T_wc"], z["K"].astype(np.float64), z["timestamps"]
        for i in range(self.n_frames):
            d = depth[i].astype(np.float32)
            yield Frame(
                index=i,
                image=left[i],
                image_right=right[i],
                K=K.copy(),
                depth_gt=np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0)),
                T_wc=T_wc[i].astype(np.float64),
                timestamp=float(ts[i]),
            )

    def files(self) -> list[Path]:
        return [self.path]


class SyntheticNpzDataset:
    """Lists synthetic npz clips."""

    name = "synthetic"
    Options = Options

    def __init__(self, root: Path, options: dict | None = None) -> None:
        """Args: root: folder of npz clips. options: `Options` fields."""
        self.root = Path(root)
        self.options = parse_options(Options, options, self.name)

    def sequences(self) -> list[SyntheticNpzSequence]:
        """Every npz clip, sorted by name."""
        if not self.root.is_dir():
            raise DataError(f"{self.root}: missing synthetic dataset folder")
        paths = sorted(self.root.glob(self.options.glob))
        if self.options.sequences:
            paths = [p for p in paths if p.stem in self.options.sequences]
        if not paths:
            raise DataError(f"{self.root}: no clips match {self.options.glob!r}")
        return [self._sequence(p) for p in paths]

    def _sequence(self, path: Path) -> SyntheticNpzSequence:
        with _load(path) as z:
            missing = [k for k in REQUIRED if k not in z.files]
            if missing:
                raise DataError(f"{path}: missing member(s) {missing}; expected {list(REQUIRED)}")
            left, right, depth, T_wc = z["left"], z["right"], z["depth"], z["T_wc"]
            n = left.shape[0]
            if left.ndim != 4 or left.shape[3] != 3 or left.dtype != np.uint8:
                raise DataError(f"{path}: 'left' is {left.dtype} {left.shape}, expected uint8 (T, H, W, 3)")
            h, w = left.shape[1:3]
            for name, arr, shape in (
                ("right", right, (n, h, w, 3)),
                ("depth", depth, (n, h, w)),
                ("T_wc", T_wc, (n, 4, 4)),
                ("timestamps", z["timestamps"], (n,)),
            ):
                if arr.shape != shape:
                    raise DataError(f"{path}: '{name}' has shape {arr.shape}, expected {shape}")
            for i in range(n):
                check_rigid(T_wc[i], f"{path}: T_wc[{i}]")
            stereo = StereoCalibration(
                K_left=z["K_left"].astype(np.float64),
                dist_left=z["dist_left"].astype(np.float64).ravel(),
                K_right=z["K_right"].astype(np.float64),
                dist_right=z["dist_right"].astype(np.float64).ravel(),
                R=z["R"].astype(np.float64),
                T=z["T"].astype(np.float64).ravel(),
                image_size=(int(w), int(h)),
            )
            fps = float(z["fps"])
            # An ideal rig (R = I, no distortion) is already rectified; the calibration stays available either way.
            rectified = bool(z["rectified"]) if "rectified" in z.files else False
        return SyntheticNpzSequence(
            dataset=self.name,
            id=safe_id(path.stem),
            root=path.parent,
            stereo=stereo,
            rectified=rectified,
            baseline_mm=stereo.baseline_mm if rectified else None,
            fps=fps,
            path=path,
            n_frames=n,
        )
