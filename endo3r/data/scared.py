"""SCARED (MICCAI 2019 EndoVis depth challenge) adapter, raw layout as downloaded (`scared_toolkit` README).

Layout read (one sequence per keyframe folder that has a video)::

    <root>/dataset_N/keyframe_M/
        endoscope_calibration.yaml     OpenCV FileStorage: K1 (or M1), K2 (or M2), D1, D2, R, T
        data/rgb.mp4                   stereo video, left stacked over right
        data/frame_data/ | data/frame_data.tar.gz
            frame_dataXXXXXX.json      0-based; "camera-pose" 4x4 world->camera (world = keyframe left camera, mm),
                                       "camera-calibration" {KL, KR, DL, DR, R, T}
        data/scene_points/ | data/scene_points.tar.gz      (optional: depth is None without it)
            scene_pointsXXXXXX.tiff    float32 XYZ (mm) in the left camera, left rows stacked over right; 0 = unknown

Both the untarred folders and the `.tar.gz` archives are read (folders win); archives are streamed, and members
stored out of frame order (`tar` keeps directory order) are spilled to a temporary folder until their turn.
Output: `T_wc` = inverse of `camera-pose` (camera -> keyframe camera), `depth_gt` = Z of the left half of the
scene points, `K` = the calibration's left K at the video's half-frame size.
Without `endoscope_calibration.yaml`, the first JSON's `camera-calibration` is used.

Unconfirmed (no source read states them): the full key list of the yaml; pose translation in mm (inferred from the
toolkit); the calibration's T in mm (a baseline outside `baseline_range_mm`, 1 .. 30 mm by default, is rejected as
a file in other units); the video frame rate (taken from the container); whether every test-set frame has scene points.
Keyframe folders without `data/rgb.mp4` (keyframe 5 is a single frame) are skipped with a log message.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from endo3r.data._common import (
    MemberStore,
    StereoBaselineOptions,
    as_matrix,
    baseline_option_key,
    check_baseline_mm,
    check_baseline_range,
    check_rigid,
    glob_visible,
    invert_rigid,
    parse_options,
    read_tiff,
    safe_id,
    split_folders,
)
from endo3r.data._video import check_frame_count, iter_video, split_stacked, video_info
from endo3r.data.schema import DataError, Frame, Sequence, StereoCalibration, isolate

log = logging.getLogger(__name__)


@dataclass
class Options(StereoBaselineOptions):
    """SCARED layout settings (defaults: the raw release)."""

    dataset_glob: str = "dataset_*"
    """Glob of dataset folders under the root (`dataset*` also matches the underscore-less re-packaging)."""
    keyframe_glob: str = "keyframe*"
    """Glob of keyframe folders inside a dataset folder (`keyframe_1` of the release, `keyframe1` of the
    underscore-less re-packaging)."""
    video: str = "data/rgb.mp4"
    """Stacked stereo video, relative to the keyframe folder."""
    frame_data: str = "data/frame_data"
    """Folder of per-frame JSON (or the same path + `.tar.gz`), relative to the keyframe folder."""
    scene_points: str = "data/scene_points"
    """Folder of per-frame point-map TIFFs (or the same path + `.tar.gz`), relative to the keyframe folder."""
    calibration: str = "endoscope_calibration.yaml"
    """OpenCV FileStorage calibration, relative to the keyframe folder."""
    frame_data_regex: str = r"frame_data(\d+)\.json"
    """Full-match regex of a frame-data file name; group 1 is the 0-based frame index."""
    scene_points_name: str = "scene_points{:06d}.tiff"
    """Point-map file name for a frame index."""
    sequences: list[str] = field(default_factory=list)
    """Only these sequence ids (e.g. `dataset1_keyframe2`); empty = all."""


def _read_yaml_calibration(path: Path, image_size: tuple[int, int]) -> StereoCalibration:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:  # a parse error surfaces as SystemError through the Python binding
        raise DataError(f"{path}: cannot parse OpenCV FileStorage calibration ({err})") from err
    if not fs.isOpened():
        raise DataError(f"{path}: cannot open OpenCV FileStorage calibration")

    def mat(*names: str) -> np.ndarray:
        for name in names:
            node = fs.getNode(name)
            if not node.empty():
                try:
                    m = node.mat()
                except cv2.error:  # a scalar or string where a matrix belongs: OpenCV asserts instead of None
                    m = None
                if m is None:
                    raise DataError(f"{path}: key {name} is not an OpenCV matrix")
                return np.asarray(m, dtype=np.float64)
        raise DataError(f"{path}: missing key {' / '.join(names)} (expected K1/M1, K2/M2, D1, D2, R, T)")

    try:
        calib = StereoCalibration(
            K_left=as_matrix(mat("K1", "M1"), (3, 3), f"{path}: K1"),
            dist_left=mat("D1").ravel(),
            K_right=as_matrix(mat("K2", "M2"), (3, 3), f"{path}: K2"),
            dist_right=mat("D2").ravel(),
            R=as_matrix(mat("R"), (3, 3), f"{path}: R"),
            T=as_matrix(mat("T"), (3,), f"{path}: T"),
            image_size=image_size,
        )
    finally:
        fs.release()
    return calib


def _json_calibration(doc: dict, where: str, image_size: tuple[int, int]) -> StereoCalibration:
    cal = doc.get("camera-calibration")
    if not isinstance(cal, dict):
        raise DataError(f"{where}: missing 'camera-calibration' object (expected keys KL, KR, DL, DR, R, T)")
    missing = [k for k in ("KL", "KR", "DL", "DR", "R", "T") if k not in cal]
    if missing:
        raise DataError(f"{where}: 'camera-calibration' lacks {missing} (expected KL, KR, DL, DR, R, T)")
    return StereoCalibration(
        K_left=as_matrix(cal["KL"], (3, 3), f"{where}: KL"),
        dist_left=np.asarray(cal["DL"], dtype=np.float64).ravel(),
        K_right=as_matrix(cal["KR"], (3, 3), f"{where}: KR"),
        dist_right=np.asarray(cal["DR"], dtype=np.float64).ravel(),
        R=as_matrix(cal["R"], (3, 3), f"{where}: R"),
        T=as_matrix(cal["T"], (3,), f"{where}: T"),
        image_size=image_size,
    )


@dataclass
class ScaredSequence(Sequence):
    """One SCARED keyframe video with per-frame poses and (optional) point maps."""

    video: Path = Path()
    """The stacked stereo video."""
    T_wc: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    """(N, 4, 4) camera -> keyframe-camera transforms, mm."""
    points: MemberStore | None = None
    """Where the scene-point TIFFs are, or None when the sequence has none."""
    points_names: list[str] = field(default_factory=list)
    """Scene-point file name per frame."""

    def __len__(self) -> int:
        return int(self.T_wc.shape[0])

    def _iter_frames(self) -> Iterator[Frame]:
        n = len(self)
        points = self.points.iter_ordered(self.points_names) if self.points is not None else None
        w, h = self.stereo.image_size
        for i, stacked in enumerate(iter_video(self.video, n)):
            left, right = split_stacked(stacked, self.video, i)
            if left.shape[:2] != (h, w):
                raise DataError(
                    f"{self.video}: frame {i} is {left.shape[1]}x{left.shape[0]} per view, expected {w}x{h}"
                )
            depth = None
            if points is not None:
                name, data = next(points)
                xyz = read_tiff(data, f"{self.points.path}:{name} (frame {i})")
                if xyz.ndim != 3 or xyz.shape[2] != 3 or xyz.shape[1] != w or xyz.shape[0] not in (h, 2 * h):
                    raise DataError(
                        f"{self.points.path}:{name} (frame {i}): point map has shape {xyz.shape}, "
                        f"expected ({2 * h} or {h}, {w}, 3) float XYZ"
                    )
                z = xyz[:h, :, 2].astype(np.float32)
                depth = np.where(np.isfinite(z) & (z > 0), z, np.float32(0.0))
            yield Frame(
                index=i,
                image=left,
                image_right=right,
                K=self.stereo.K_left.copy(),
                depth_gt=depth,
                T_wc=self.T_wc[i].copy(),
                timestamp=i / self.fps if self.fps else None,
            )


def _dataset_part(ds: Path) -> str:
    """The part of a sequence id that names its dataset folder (`dataset_1` -> `dataset1`)."""
    return safe_id(ds.name.replace("_", ""))


def _sequence_id(ds: Path, kf: Path) -> str:
    """Sequence id of a keyframe folder: `dataset_1/keyframe_2` -> `dataset1_keyframe2`."""
    return safe_id(ds.name.replace("_", ""), kf.name.replace("_", ""))


class ScaredDataset:
    """Lists SCARED keyframe sequences under a root folder."""

    name = "scared"
    Options = Options

    def __init__(self, root: Path, options: dict | None = None) -> None:
        """Args: root: folder holding `dataset_N/`. options: `Options` fields."""
        self.root = Path(root)
        self.options = parse_options(Options, options, self.name)
        # checked once here; every sequence's calibration is compared with the parsed (min, max)
        self.baseline_range = check_baseline_range(self.options.baseline_range_mm, baseline_option_key(self.name))

    def sequences(self) -> list[ScaredSequence]:
        """Every keyframe folder with a video, sorted by dataset and keyframe number."""
        if not self.root.is_dir():
            raise DataError(f"{self.root}: missing SCARED root folder")
        o = self.options
        out = []
        for ds in sorted(glob_visible(self.root, o.dataset_glob, kind="dir")):
            keyframes, no_video = self._keyframes(ds)
            for kf in no_video:
                log.info("skipping %s: no %s (single-frame keyframe)", kf, o.video)
            for kf in keyframes:
                seq_id = _sequence_id(ds, kf)
                out.append(isolate(lambda kf=kf, seq_id=seq_id: self._sequence(kf, seq_id), self.name, seq_id, kf))
        if not out:
            hint = ""
            if next(self.root.glob("*/*/data/left"), None) or next(self.root.glob("*/*/left"), None):
                # EndoDAC-style exports of the videos as left/ (and right/) image folders
                hint = (
                    "; this looks like a pre-processed copy (left/ image folders): Endo3R reads the release itself, "
                    f"each keyframe's {o.video} with its calibration (the README's Real-data workflow)"
                )
            raise DataError(
                f"{self.root}: no SCARED keyframe folders with {o.video} under {o.dataset_glob}/{o.keyframe_glob}"
                + hint
            )
        return out

    def skipped_folders(self) -> list[tuple[Path, str]]:
        """Keyframe folders that `sequences()` leaves out for lack of a video, with why (what `check-data` reports:
        besides the release's single-frame keyframes, one whose video went missing), and dataset folders without
        any keyframe folder."""
        o = self.options
        wanted = set(o.sequences)
        _, no_keyframes = split_folders(
            self.root,
            o.dataset_glob,
            has=lambda ds: bool(glob_visible(ds, o.keyframe_glob, kind="dir")),
            # a sequence id starts with its dataset folder's part, so a selection names the dataset folders it reads
            selected=(lambda ds: any(w.startswith(_dataset_part(ds) + "_") for w in wanted)) if wanted else None,
        )
        no_video = [kf for ds in glob_visible(self.root, o.dataset_glob, kind="dir") for kf in self._keyframes(ds)[1]]
        return sorted(
            [(ds, f"no keyframe folders matching {o.keyframe_glob!r}") for ds in no_keyframes]
            + [(kf, f"no {o.video}, a single-frame keyframe or a missing video") for kf in no_video]
        )

    def _keyframes(self, ds: Path) -> tuple[list[Path], list[Path]]:
        """(selected keyframe folders of dataset folder `ds` with a video, those without one), each sorted."""
        o = self.options
        wanted = set(o.sequences)
        return split_folders(
            ds,
            o.keyframe_glob,
            has=lambda kf: (kf / o.video).is_file(),
            selected=(lambda kf: _sequence_id(ds, kf) in wanted) if wanted else None,
        )

    def _sequence(self, kf: Path, seq_id: str) -> ScaredSequence:
        o = self.options
        video = kf / o.video
        info = video_info(video)
        if info.height % 2:
            raise DataError(f"{video}: stacked stereo video has odd height {info.height}")
        image_size = (info.width, info.height // 2)

        store = MemberStore(kf / o.frame_data, "per-frame JSON (camera-pose, camera-calibration)")
        if not store.exists:
            raise DataError(f"{store.folder}: missing frame data (expected this folder or {store.archive.name})")
        regex = re.compile(o.frame_data_regex)
        names = store.list_names(regex)
        if not names:
            raise DataError(f"{store.path}: no files match {o.frame_data_regex!r}")
        by_index = {int(regex.fullmatch(n).group(1)): n for n in names}
        n = len(by_index)
        gaps = sorted(set(range(n)) - set(by_index))
        if gaps:
            raise DataError(f"{store.path}: frame data for frame {gaps[0]} missing (expected 0..{n - 1} contiguous)")
        ordered = [by_index[i] for i in range(n)]
        docs = store.read_all(ordered)
        T_wc = np.empty((n, 4, 4))
        first = None
        for i, name in enumerate(ordered):
            where = f"{store.path}:{name} (frame {i})"
            try:
                doc = json.loads(docs[name])
            except (json.JSONDecodeError, UnicodeDecodeError) as err:
                raise DataError(f"{where}: malformed JSON ({err})") from err
            if not isinstance(doc, dict) or "camera-pose" not in doc:
                raise DataError(f"{where}: missing 'camera-pose' (expected a 4x4 world->camera matrix)")
            T_cw = check_rigid(as_matrix(doc["camera-pose"], (4, 4), f"{where}: camera-pose"), f"{where}: camera-pose")
            T_wc[i] = invert_rigid(T_cw)
            if first is None:
                first = doc
        check_frame_count(video, info, n, f"{store.path} ({o.frame_data_regex})")

        calib_path = kf / o.calibration
        if calib_path.is_file():
            stereo = _read_yaml_calibration(calib_path, image_size)
        else:
            log.info("%s: no %s, using camera-calibration of the first frame JSON", kf, o.calibration)
            stereo = _json_calibration(first, f"{store.path}:{ordered[0]}", image_size)
        check_baseline_mm(
            stereo.baseline_mm,
            calib_path if calib_path.is_file() else f"{store.path}:{ordered[0]} (camera-calibration)",
            baseline_option_key(self.name),
            self.baseline_range,
        )

        points = MemberStore(kf / o.scene_points, "scene-point TIFF")
        return ScaredSequence(
            dataset=self.name,
            id=seq_id,
            root=kf,
            stereo=stereo,
            fps=info.fps,
            meta={"dataset_folder": kf.parent.name, "keyframe_folder": kf.name, "has_depth": points.exists},
            video=video,
            T_wc=T_wc,
            points=points if points.exists else None,
            points_names=[o.scene_points_name.format(i) for i in range(n)],
        )
