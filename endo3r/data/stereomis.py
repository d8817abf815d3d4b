"""StereoMIS (Hayoz et al. 2023, da Vinci Xi, in-vivo porcine) adapter (Zenodo record 7727692, v0.0.1).

Layout read::

    <root>/sequences.txt              optional csv: a header line, then `<sequence>,<stride>` lines
    <root>/<seq>/                     (without sequences.txt: every folder holding the calibration file)
        *.mp4                         one stereo video, left stacked over right, 1280x1024 per view
        StereoCalibration.ini         [StereoLeft] / [StereoRight]: res_x res_y fc_x fc_y cc_x cc_y kc_0..kc_7;
                                      [StereoRight] also R_0..R_8 (row-major, left -> right) and T_0..T_2 (mm)
        groundtruth.txt               TUM/Freiburg "timestamp tx ty tz qx qy qz qw", '#' comments, metres,
                                      camera-to-world of the left camera; line k = video frame k
        {train,test}_split.csv        a header line, then `start,end` frame ranges (not read, see below)

Sources: the `sequences.txt` and split formats, and the line-index matching of poses to frames, as the
marslicy/StereoMIS-Dataset-in-Pytorch `dataset.py` reader uses them; the native 1280x1024 per view as
robust-pose-estimator `scripts/preprocess_video_data.py` reads the videos.

Output: raw (unrectified) stereo frames with `Sequence.stereo`, `T_wc` in mm, timestamps relative to the first
ground-truth line, no depth.

Frames and poses: pose line k belongs to video frame k. A video with more frames than poses is read up to the last
pose, with a warning (the frames past it have no pose and are dropped, as the reference reader never indexes them);
a video with fewer frames than poses is an error. `use_stride: true` keeps every stride-th frame (and its pose) with
the stride of the sequence's `sequences.txt` line; by default every frame is read (the listing's first column only).

Not matched to the reference: the train / test split ranges are not read: whole videos are prepared and evaluated,
not the `{split}_split.csv` ranges the reference samples its frame pairs from (its index arithmetic, start // 2 * 2 +
1 + i * stride paired with the frame a stride later, does not define a plain frame range to reproduce here).

Unconfirmed: the ground-truth timestamp unit (not found in any source: seconds as in TUM, set
`timestamp_scale_s`); the timestamp JSON (not read); the calibration's translation unit (taken as mm; a baseline
outside `baseline_range_mm`, 1 .. 30 mm by default, is rejected as a file in other units). Masks are not read.
"""

from __future__ import annotations

import configparser
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endo3r.data._common import (
    BASELINE_RANGE_MM,
    StereoBaselineOptions,
    baseline_option_key,
    check_baseline_mm,
    check_baseline_range,
    glob_visible,
    parse_options,
    quat_to_rotation,
    require_file,
    safe_id,
    split_folders,
)
from endo3r.data._video import check_frame_count, iter_video, split_stacked, video_info
from endo3r.data.schema import DataError, Frame, Sequence, StereoCalibration, isolate


@dataclass
class Options(StereoBaselineOptions):
    """StereoMIS layout settings."""

    sequences_file: str = "sequences.txt"
    """Csv listing sequence folders (header line, then `<sequence>,<stride>`); when absent every folder with a
    calibration."""
    video_glob: str = "*.mp4"
    """Glob inside a sequence folder matching exactly one stereo video (hidden files such as `._x.mp4` ignored)."""
    calibration: str = "StereoCalibration.ini"
    """Calibration file inside a sequence folder."""
    groundtruth: str = "groundtruth.txt"
    """TUM trajectory inside a sequence folder."""
    translation_scale_mm: float = 1000.0
    """Millimetres per ground-truth translation unit (metres)."""
    timestamp_scale_s: float = 1.0
    """Seconds per ground-truth timestamp unit: 1 for TUM's seconds; e.g. 1e-9 if a file holds integer nanoseconds
    (the release's unit is unconfirmed; public readers accept both forms)."""
    sequences: list[str] = field(default_factory=list)
    """Only these sequence ids (folder names); empty = all."""
    use_stride: bool = False
    """Keep every stride-th frame, the stride being the second column of the sequence's `sequences_file` line (the
    reference reader's sampling step); False reads every frame. Needs the sequences file."""


def read_calibration(path: Path, baseline_range_mm: tuple[float, float] = BASELINE_RANGE_MM) -> StereoCalibration:
    """Read `StereoCalibration.ini` into a StereoCalibration (X_r = R X_l + T, mm).

    Args:
        path: the INI file.
        baseline_range_mm: (min, max) accepted |T| in mm, as `check_baseline_range` returns it.

    Raises:
        DataError: a missing or malformed key, or a baseline outside `baseline_range_mm` (T not in mm).
    """
    cfg = configparser.ConfigParser()
    try:
        if not cfg.read(require_file(path, "stereo calibration INI")):
            raise DataError(f"{path}: cannot read stereo calibration")
    except configparser.Error as err:
        raise DataError(f"{path}: malformed INI ({err})") from err

    def num(section: str, key: str) -> float:
        if section not in cfg or key not in cfg[section]:
            raise DataError(f"{path}: missing [{section}] {key}")
        try:
            return float(cfg[section][key])
        except ValueError as err:
            raise DataError(f"{path}: [{section}] {key} = {cfg[section][key]!r} is not a number") from err

    def camera(section: str) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        K = np.array(
            [
                [num(section, "fc_x"), 0.0, num(section, "cc_x")],
                [0.0, num(section, "fc_y"), num(section, "cc_y")],
                [0, 0, 1.0],
            ]
        )
        dist = [num(section, f"kc_{i}") for i in range(8) if f"kc_{i}" in cfg[section]]
        return K, np.asarray(dist), (int(num(section, "res_x")), int(num(section, "res_y")))

    K_l, d_l, size_l = camera("StereoLeft")
    K_r, d_r, size_r = camera("StereoRight")
    if size_l != size_r:
        raise DataError(f"{path}: left resolution {size_l} differs from right {size_r}")
    R = np.array([num("StereoRight", f"R_{i}") for i in range(9)]).reshape(3, 3)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
        raise DataError(f"{path}: [StereoRight] R_0..R_8 is not a rotation matrix")
    T = np.array([num("StereoRight", f"T_{i}") for i in range(3)])
    check_baseline_mm(float(np.linalg.norm(T)), path, baseline_option_key("stereomis"), baseline_range_mm)
    return StereoCalibration(K_left=K_l, dist_left=d_l, K_right=K_r, dist_right=d_r, R=R, T=T, image_size=size_l)


def read_tum(path: Path, scale_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (timestamps (N,), T_wc (N, 4, 4) with translation * `scale_mm`)."""
    ts, poses = [], []
    for lineno, line in enumerate(require_file(path, "TUM ground-truth trajectory").read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise DataError(f"{path}: line {lineno}: {len(parts)} fields, expected 8 (timestamp tx ty tz qx qy qz qw)")
        try:
            vals = np.asarray([float(p) for p in parts])
        except ValueError as err:
            raise DataError(f"{path}: line {lineno}: not numbers ({err})") from err
        try:
            R = quat_to_rotation(vals[4:8])
        except ValueError as err:
            raise DataError(f"{path}: line {lineno}: {err}") from err
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = vals[1:4] * scale_mm
        ts.append(vals[0])
        poses.append(T)
    if not poses:
        raise DataError(f"{path}: no poses")
    ts = np.asarray(ts)
    # Poses are matched to video frames by line order, so time must run forwards; a repeated time is a repeated
    # line (two frames cannot be taken at once), which check-data's strictly increasing timestamps refuse too.
    back = np.flatnonzero(np.diff(ts) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise DataError(
            f"{path}: timestamp {float(ts[i])} of pose {i} is not later than {float(ts[i - 1])} of pose {i - 1}; "
            f"expected one line per video frame in time order"
        )
    return ts, np.stack(poses)


@dataclass
class StereoMisSequence(Sequence):
    """One StereoMIS recording: stacked stereo video and its TUM trajectory."""

    video: Path = Path()
    """The stacked stereo video."""
    T_wc: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    """(N, 4, 4) camera-to-world, mm."""
    timestamps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(N,) seconds from the first ground-truth line."""
    stride: int = 1
    """Every stride-th video frame (and pose) is a frame of this sequence."""
    n_source_frames: int = 0
    """Video frames read, before striding: the pose count (frames past the last pose are dropped)."""

    def __len__(self) -> int:
        return int(self.T_wc.shape[0])

    def _iter_frames(self) -> Iterator[Frame]:
        w, h = self.stereo.image_size
        for i, stacked in enumerate(iter_video(self.video, self.n_source_frames, self.stride)):
            left, right = split_stacked(stacked, self.video, i)
            if left.shape[:2] != (h, w):
                raise DataError(
                    f"{self.video}: frame {i} views are {left.shape[1]}x{left.shape[0]}, calibration says {w}x{h}"
                )
            yield Frame(
                index=i,
                image=left,
                image_right=right,
                K=self.stereo.K_left.copy(),
                T_wc=self.T_wc[i].copy(),
                timestamp=float(self.timestamps[i]),
            )


class StereoMisDataset:
    """Lists StereoMIS sequences."""

    name = "stereomis"
    Options = Options

    def __init__(self, root: Path, options: dict | None = None) -> None:
        """Args: root: the `StereoMIS` folder. options: `Options` fields."""
        self.root = Path(root)
        self.options = parse_options(Options, options, self.name)
        # checked once here; every sequence's calibration is compared with the parsed (min, max)
        self.baseline_range = check_baseline_range(self.options.baseline_range_mm, baseline_option_key(self.name))

    def sequences(self) -> list[StereoMisSequence]:
        """Sequences from `sequences.txt` (in its order), or every folder with a calibration file (sorted)."""
        o = self.options
        if not self.root.is_dir():
            raise DataError(f"{self.root}: missing StereoMIS root folder")
        listing = self.root / o.sequences_file
        if listing.is_file():
            listed = self._listed(listing)
            if o.sequences:
                listed = [(p, stride) for p, stride in listed if p.name in o.sequences]
        else:
            if o.use_stride:
                raise DataError(f"{listing}: missing; source.options.use_stride takes the strides from it")
            listed = [(p, 1) for p in self._unlisted_folders()[0]]
        if not listed:
            raise DataError(
                f"{self.root}: no StereoMIS sequences (no {o.sequences_file}, no folders with {o.calibration})"
            )
        return [isolate(lambda p=p, k=k: self._sequence(p, k), self.name, safe_id(p.name), p) for p, k in listed]

    def _listed(self, listing: Path) -> list[tuple[Path, int]]:
        """(folder, stride) per line of the sequences file, in its order; the stride is read with `use_stride` only
        (1 otherwise)."""
        lines = [(n, ln) for n, ln in enumerate(listing.read_text().splitlines(), 1) if ln.strip()]
        # The released file starts with a header line; a hand-written one may not, so the first line is data
        # exactly when it names an existing sequence folder.
        if lines and not (self.root / lines[0][1].split(",")[0].strip()).is_dir():
            lines = lines[1:]
        out: list[tuple[Path, int]] = []
        for lineno, line in lines:
            cells = [c.strip() for c in line.split(",")]
            stride = 1
            if self.options.use_stride:
                try:
                    stride = int(cells[1])
                except (IndexError, ValueError):
                    stride = 0
                if stride < 1:
                    raise DataError(
                        f"{listing}: line {lineno}: {line.strip()!r} has no stride; expected '<sequence>,<stride>' "
                        "with a whole stride >= 1 (source.options.use_stride)"
                    )
            out.append((self.root / cells[0], stride))
        return out

    def skipped_folders(self) -> list[tuple[Path, str]]:
        """Folders of the root that `sequences()` leaves out for lack of a calibration file, with why (what
        `check-data` reports). Only without a sequences file: with one, every listed folder is read or fails."""
        o = self.options
        if (self.root / o.sequences_file).is_file():
            return []
        _, lacking = self._unlisted_folders()
        return [(p, f"no {o.calibration}, and no {o.sequences_file} in the root lists the sequences") for p in lacking]

    def _unlisted_folders(self) -> tuple[list[Path], list[Path]]:
        """Without a sequences file: (selected folders of the root with a calibration file, those without one)."""
        o = self.options
        return split_folders(
            self.root,
            "*",
            has=lambda p: (p / o.calibration).is_file(),
            selected=(lambda p: p.name in o.sequences) if o.sequences else None,
        )

    def _sequence(self, seq: Path, stride: int = 1) -> StereoMisSequence:
        o = self.options
        if not seq.is_dir():
            raise DataError(f"{seq}: sequence folder listed in {self.root / o.sequences_file} is missing")
        videos = sorted(glob_visible(seq, o.video_glob, kind="file"))
        if len(videos) != 1:
            raise DataError(
                f"{seq}: expected exactly one video matching {o.video_glob!r}, found {[v.name for v in videos]}"
            )
        stereo = read_calibration(seq / o.calibration, self.baseline_range)
        ts, T_wc = read_tum(seq / o.groundtruth, o.translation_scale_mm)
        info = video_info(videos[0])
        check_frame_count(videos[0], info, len(T_wc), str(seq / o.groundtruth), longer="warn", counting="poses")
        if (info.width, info.height // 2) != stereo.image_size:
            raise DataError(
                f"{videos[0]}: {info.width}x{info.height} stacked frames, expected "
                f"{stereo.image_size[0]}x{2 * stereo.image_size[1]} from {seq / o.calibration}"
            )
        return StereoMisSequence(
            dataset=self.name,
            id=safe_id(seq.name),
            root=seq,
            stereo=stereo,
            fps=info.fps,
            meta={"video": videos[0].name, "stride": stride},
            video=videos[0],
            T_wc=T_wc[::stride],
            timestamps=((ts - ts[0]) * o.timestamp_scale_s)[::stride],
            stride=stride,
            n_source_frames=len(T_wc),
        )
