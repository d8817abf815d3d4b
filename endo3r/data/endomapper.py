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
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endo3r.backends.undistort import PINHOLE_MODELS, colmap_pinhole_view
from endo3r.data._common import glob_visible, invert_rigid, natural_key, parse_options, read_image_rgb, safe_id
from endo3r.data.schema import ColmapCamera, DataError, Frame, Sequence, isolate

log = logging.getLogger(__name__)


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
    """Only these sequence ids (folder names); empty = all."""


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

    def sequences(self) -> list[EndomapperSequence]:
        """Every folder with a model folder, sorted by name."""
        o = self.options
        if not self.root.is_dir():
            raise DataError(f"{self.root}: missing Endomapper root folder")
        folders = sorted(p for p in glob_visible(self.root, o.sequence_glob, kind="dir") if (p / o.model_dir).is_dir())
        if o.sequences:
            folders = [p for p in folders if p.name in o.sequences]
        if not folders:
            raise DataError(f"{self.root}: no sequence folders with a COLMAP model in {o.model_dir!r}")
        return [isolate(lambda p=p: self._sequence(p), self.name, safe_id(p.name), p) for p in folders]

    def skipped_folders(self) -> list[tuple[Path, str]]:
        """Folders matching `sequence_glob` that `sequences()` leaves out for lack of a model folder, with why (what
        `check-data` reports: a sequence whose model went missing would otherwise just vanish)."""
        o = self.options
        if not self.root.is_dir():
            return []
        folders = glob_visible(self.root, o.sequence_glob, kind="dir")
        return [
            (p, f"no COLMAP model folder {o.model_dir}")
            for p in sorted(folders)
            if not (p / o.model_dir).is_dir() and (not o.sequences or p.name in o.sequences)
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
