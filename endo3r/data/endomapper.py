"""Endomapper adapter: a COLMAP model plus its image folder per sequence (Endomapper, Sci. Data 2023).

Layout read (the release's own file layout, calibration format and COLMAP folder names were NOT found; these
are settings)::

    <root>/<sequence>/
        <model_dir>/     COLMAP model (cameras/images/points3D .bin or .txt), read with `pycolmap.Reconstruction`
        <image_dir>/     the images the model names (`Image.name`, relative to this folder)

Frames = the model's registered images sorted by name, digit runs compared as numbers. `T_wc` = inverse of
`cam_from_world()`, times `scale_to_mm` (a COLMAP model has an arbitrary scale: 1.0 keeps model units). `K` = the
camera's `calibration_matrix()` shifted by -0.5 px, because COLMAP puts the centre of the top-left pixel at
(0.5, 0.5) and OpenCV at (0, 0).

Distorted models (every model but SIMPLE_PINHOLE / PINHOLE; Endomapper's real cameras are fisheye): the model goes
into `Sequence.colmap_camera` and `K` is the pinhole of the undistorted view
(`endo3r.backends.undistort.colmap_pinhole_view`: the camera's focal lengths and principal point, the raw size).
`Frame.image` stays the raw distorted image; the `rectify` stage resamples it to that pinhole view, as it does for
C3VD's omnidirectional images. The parameters are also kept in `Sequence.meta`.
No depth. All images of a sequence must share one camera.

Unregistered frames: COLMAP leaves some video frames out (motion blur, fluid, a view it cannot place), and a hole can
span minutes. The frame number of an image is the last digit run of its name (`frame_000123.png` -> 123); where
consecutive registered frames differ by more than the video's step (`frame_step`, or the smallest difference seen),
the sequence is split there into contiguous segments, each its own `Sequence` named `<folder>_<first frame number>`,
so optical flow and stride-1 clips never pair frames across a hole. Segments shorter than `min_segment_frames` are
dropped (logged). A model without gaps stays one sequence named after its folder. `Sequence.meta["source_frames"]`
holds each frame's number. Names without a number (or numbers out of name order) cannot show gaps: such a model
stays one sequence, with a warning.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from endo3r.backends.undistort import PINHOLE_MODELS, colmap_pinhole_view
from endo3r.data._common import (
    frame_number,
    invert_rigid,
    natural_key,
    parse_options,
    read_image_rgb,
    safe_id,
    split_folders,
)
from endo3r.data._frame_numbers import contiguous_runs
from endo3r.data.schema import BrokenSequence, ColmapCamera, DataError, Frame, Sequence, isolate

log = logging.getLogger(__name__)

_SEGMENT_ID = re.compile(r".+_(\d+)")
"""A segment id `<folder id>_<first frame number>`; group 1 is the number."""


@dataclass
class Options:
    """Endomapper layout settings."""

    sequence_glob: str = "*"
    """Glob of sequence folders under the root (folders without a model are ignored)."""
    model_dir: str = "sparse/0"
    """COLMAP model folder inside a sequence folder."""
    image_dir: str = "images"
    """Image folder inside a sequence folder (COLMAP image names are relative to it)."""
    scale_to_mm: float = 1.0
    """Millimetres per COLMAP model unit."""
    sequences: list[str] = field(default_factory=list)
    """Only these sequence ids: folder names or their unit ids (all of a folder's segments), or segment ids
    `<folder>_<first frame>`; empty = all."""
    min_segment_frames: int = 8
    """When a sequence is split at unregistered frames, segments with fewer frames are dropped: 8 is the training clip
    length (configs/stages/pack.yaml `clip_len`), so a shorter run gives no clip. A model without gaps is kept whole
    at any length."""
    frame_step: int = 0
    """Difference of the frame numbers in the names of two consecutive video frames (e.g. 5 for every 5th frame
    extracted); 0 = the smallest difference between consecutive registered frames. A larger difference is a gap."""


@dataclass
class EndomapperSequence(Sequence):
    """Registered images of one COLMAP model."""

    images: list[Path] = field(default_factory=list)
    """Image file per frame."""
    T_wc: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    """(N, 4, 4) camera-to-world, mm (model units * scale_to_mm)."""
    K: np.ndarray = field(default_factory=lambda: np.eye(3))
    """(3, 3) intrinsics, OpenCV pixel convention; with `colmap_camera` set, those of the undistorted view."""
    image_size: tuple[int, int] = (0, 0)
    """(W, H) of the COLMAP camera."""

    def __len__(self) -> int:
        return len(self.images)

    def _iter_frames(self) -> Iterator[Frame]:
        w, h = self.image_size
        for i, path in enumerate(self.images):
            image = read_image_rgb(path, i)
            if image.shape[:2] != (h, w):
                raise DataError(
                    f"{path} (frame {i}): image is {image.shape[1]}x{image.shape[0]}, COLMAP camera says {w}x{h}"
                )
            yield Frame(index=i, image=image, K=self.K.copy(), T_wc=self.T_wc[i].copy())


class EndomapperDataset:
    """Lists Endomapper sequences that have a COLMAP model."""

    name = "endomapper"
    Options = Options

    def __init__(self, root: Path, options: dict | None = None) -> None:
        """Args: root: folder of sequence folders. options: `Options` fields."""
        self.root = Path(root)
        self.options = parse_options(Options, options, self.name)
        if self.options.scale_to_mm <= 0:
            raise ValueError(f"endomapper.options.scale_to_mm: expected > 0, got {self.options.scale_to_mm}")
        if self.options.min_segment_frames < 1:
            raise ValueError(
                f"endomapper.options.min_segment_frames: expected >= 1, got {self.options.min_segment_frames}"
            )
        if self.options.frame_step < 0:
            raise ValueError(
                f"endomapper.options.frame_step: expected >= 0 (0 = inferred), got {self.options.frame_step}"
            )

    def sequences(self) -> list[EndomapperSequence | BrokenSequence]:
        """Every folder with a model folder, sorted by name; a model with unregistered frames gives one sequence per
        contiguous segment (see the module docstring)."""
        o = self.options
        if not self.root.is_dir():
            raise DataError(f"{self.root}: missing Endomapper root folder")
        folders, _ = self._folders()
        wanted = set(o.sequences)
        named = {w for w in wanted if any(_names(p, [w]) for p in folders)}  # ids that name a whole folder
        if not folders:
            raise DataError(f"{self.root}: no sequence folders with a COLMAP model in {o.model_dir!r}")
        out: list[EndomapperSequence | BrokenSequence] = []
        for p in folders:
            # isolate hands back what its builder returns, here the folder's list of segments, or a BrokenSequence
            built: list[EndomapperSequence] | BrokenSequence = isolate(
                lambda p=p: self._segments(p), self.name, safe_id(p.name), p
            )
            segments = built if isinstance(built, list) else [built]
            if wanted and not _names(p, wanted):
                # a folder that cannot be read stays listed broken when a selected segment id is its (the segment
                # must fail, not vanish), not when that id names another folder (`Seq_5` beside `Seq`)
                asked = _segment_ids_of(p, wanted - named)
                segments = [s for s in segments if s.id in wanted or (isinstance(s, BrokenSequence) and asked)]
            out.extend(segments)
        return out

    def skipped_folders(self) -> list[tuple[Path, str]]:
        """Folders matching `sequence_glob` that `sequences()` leaves out for lack of a model folder, with why (what
        `check-data` reports: a sequence whose model went missing would otherwise just vanish)."""
        _, lacking = self._folders()
        return [(p, f"no COLMAP model folder {self.options.model_dir}") for p in lacking]

    def _folders(self) -> tuple[list[Path], list[Path]]:
        """(selected folders matching `sequence_glob` with a model folder, those without one), each sorted by name."""
        return split_folders(
            self.root,
            self.options.sequence_glob,
            has=lambda p: (p / self.options.model_dir).is_dir(),
            selected=self._selected,
        )

    def _selected(self, folder: Path) -> bool:
        """Whether the `sequences` option selects `folder`: empty, naming the folder, or naming one of its segments.

        A segment id is `safe_id(<folder>, <first frame number>)`, so the folder must be read to find the segment;
        the id's last digit run is taken as that number and the id rebuilt from the folder's name to compare.
        """
        wanted = self.options.sequences
        return not wanted or _names(folder, wanted) or bool(_segment_ids_of(folder, wanted))

    def _segments(self, seq: Path) -> list[EndomapperSequence]:
        """The folder's model as one sequence, or one per contiguous segment of registered frames."""
        whole = self._sequence(seq)
        names = whole.meta["image_names"]
        numbers = [frame_number(n) for n in names]
        if any(n is None for n in numbers) or any(b <= a for a, b in zip(numbers, numbers[1:])):
            log.warning(
                "%s: registered image names do not carry increasing frame numbers (e.g. %r); unregistered frames "
                "cannot be found, so the model stays one sequence",
                seq,
                names[0],
            )
            return [whole]
        whole.meta["source_frames"] = list(numbers)
        runs, step = contiguous_runs(numbers, self.options.frame_step)
        if len(runs) == 1:
            return [whole]
        missing = sum((numbers[b] - numbers[b - 1]) // step - 1 for b in (r.start for r in runs[1:]))
        kept = [r for r in runs if len(r) >= self.options.min_segment_frames]
        dropped = sum(len(r) for r in runs) - sum(len(r) for r in kept)
        log.warning(
            "%s: %d gap(s) of unregistered frames (about %d frames at step %d); split into %d segment(s) of >= %d "
            "frames, %d frame(s) in %d shorter segment(s) dropped (min_segment_frames)",
            seq,
            len(runs) - 1,
            missing,
            step,
            len(kept),
            self.options.min_segment_frames,
            dropped,
            len(runs) - len(kept),
        )
        if not kept:
            raise DataError(
                f"{seq / self.options.model_dir}: every contiguous run of registered frames is shorter than "
                f"min_segment_frames={self.options.min_segment_frames} (runs of {[len(r) for r in runs]} frames "
                "between unregistered ones); lower source.options.min_segment_frames to keep them"
            )
        # Named by the first frame's number, not by the segment's ordinal: the name then says where in the video the
        # segment is and stays the same when another segment is dropped or a re-run of COLMAP registers more frames.
        return [
            replace(
                whole,
                id=safe_id(seq.name, str(numbers[r.start])),
                meta={
                    **whole.meta,
                    "image_names": names[r.start : r.stop],
                    "source_frames": numbers[r.start : r.stop],
                    "segment_of": whole.id,
                },
                images=whole.images[r.start : r.stop],
                T_wc=whole.T_wc[r.start : r.stop].copy(),
            )
            for r in kept
        ]

    def _sequence(self, seq: Path) -> EndomapperSequence:
        import pycolmap  # heavy import, only when Endomapper is used

        o = self.options
        model = seq / o.model_dir
        try:
            rec = pycolmap.Reconstruction(str(model))
        except Exception as err:  # pycolmap raises plain RuntimeError/ValueError for unreadable models
            raise DataError(f"{model}: cannot read COLMAP model ({err})") from err
        # Natural order: unpadded names (`frame_2.png`, `frame_10.png`) must not sort as text.
        registered = sorted((img for img in rec.images.values() if img.has_pose), key=lambda img: natural_key(img.name))
        if not registered:
            raise DataError(f"{model}: COLMAP model has no registered images")
        cam_ids = {img.camera_id for img in registered}
        if len(cam_ids) != 1:
            raise DataError(f"{model}: images use {len(cam_ids)} cameras {sorted(cam_ids)}; expected one per sequence")
        cam = rec.cameras[cam_ids.pop()]
        camera = ColmapCamera(
            model=cam.model_name,
            width=int(cam.width),
            height=int(cam.height),
            params=tuple(float(x) for x in np.asarray(cam.params, dtype=np.float64)),
        )
        # A pinhole model's own K; for a distorting lens model the raw image is no pinhole image, and K describes
        # the view rectify undistorts it to (the same numbers: the camera's focal and principal point).
        K = colmap_pinhole_view(camera)
        lens = None if cam.model_name in PINHOLE_MODELS else camera
        T_wc = []
        for img in registered:
            T_cw = np.eye(4)
            T_cw[:3, :] = np.asarray(img.cam_from_world().matrix(), dtype=np.float64)
            T = invert_rigid(T_cw)
            T[:3, 3] *= o.scale_to_mm
            T_wc.append(T)
        images = [seq / o.image_dir / img.name for img in registered]
        missing = [p for p in images if not p.is_file()]
        if missing:
            raise DataError(f"{missing[0]}: missing image named by {model} ({len(missing)} of {len(images)} missing)")
        log.info("%s: %d registered images of %d in the model", seq.name, len(registered), rec.num_images())
        return EndomapperSequence(
            dataset=self.name,
            id=safe_id(seq.name),
            root=seq,
            colmap_camera=lens,
            meta={
                "camera_model": cam.model_name,
                "camera_params": np.asarray(cam.params, dtype=np.float64).tolist(),
                "image_names": [img.name for img in registered],
            },
            images=images,
            T_wc=np.stack(T_wc),
            K=K,
            image_size=(int(cam.width), int(cam.height)),
        )


def _names(folder: Path, ids) -> bool:
    """Whether one of `ids` names the whole folder: by its name or its unit id (`safe_id` of the name)."""
    return folder.name in ids or safe_id(folder.name) in ids


def _segment_ids_of(folder: Path, ids) -> set[str]:
    """The ids of `ids` that are segment ids of `folder`: `safe_id(<folder name>, <a frame number>)`."""
    out = set()
    for w in ids:
        m = _SEGMENT_ID.fullmatch(w)
        if m is not None and safe_id(folder.name, m.group(1)) == w:
            out.add(w)
    return out
