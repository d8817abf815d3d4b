"""Write a reconstruction as a COLMAP sparse model (cameras, rigs, frames, images, points3D) through pycolmap.

COLMAP conventions this module converts to:
- Poses are stored as `cam_from_world` (world-to-camera, OpenCV axes), quaternion (qw, qx, qy, qz) + t.
- Pixel coordinates put the centre of the top-left pixel at (0.5, 0.5), while this project (like OpenCV) puts it at
  (0, 0); so the principal point gains half a pixel: cx_colmap = cx + 0.5, cy_colmap = cy + 0.5.
- One PINHOLE camera (fx, fy, cx, cy) shared by all images; COLMAP 4.x wants every image in a frame of a rig, so the
  camera gets a trivial rig and each image a trivial frame (what `pycolmap` builds for single-camera models).
- Image names are relative to the image folder that tools are pointed at (`<out>/images`).

The points carry their colours and no tracks (the reconstruction has no 2D feature observations); Gaussian
splatting initialisers read only positions and colours.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

logger = logging.getLogger(__name__)

COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP pixel coordinate of the top-left pixel's centre (ours is 0)."""


def colmap_camera(K: np.ndarray, size_hw: tuple[int, int], camera_id: int = 1) -> pycolmap.Camera:
    """A PINHOLE `pycolmap.Camera` for intrinsics `K` (pixel centres at integers) of an (H, W) image.

    Args:
        K: (3, 3) intrinsics at the image resolution, zero skew.
        size_hw: (H, W) of the images.
        camera_id: COLMAP camera id.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"colmap_camera: K must be (3, 3), got {K.shape}")
    if abs(K[0, 1]) > 1e-9:
        raise ValueError(f"colmap_camera: PINHOLE has no skew, K[0, 1] = {K[0, 1]}")
    h, w = (int(v) for v in size_hw)
    params = [K[0, 0], K[1, 1], K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET]
    return pycolmap.Camera(camera_id=camera_id, model="PINHOLE", width=w, height=h, params=params)


def build_reconstruction(
    K: np.ndarray,
    size_hw: tuple[int, int],
    T_wc: np.ndarray,
    names: Sequence[str],
    xyz: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
) -> pycolmap.Reconstruction:
    """A `pycolmap.Reconstruction` with one camera, one registered image per pose and the points.

    Args:
        K: (3, 3) intrinsics (pixel centres at integers) at the image size.
        size_hw: (H, W) of the images.
        T_wc: (N, 4, 4) camera-to-world per image (OpenCV axes).
        names: N image names relative to the image folder.
        xyz: optional (P, 3) world points.
        rgb: optional (P, 3) uint8 colours of the points (grey when None).

    Returns:
        The reconstruction; image ids are 1..N in the order given.
    """
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.ndim != 3 or T_wc.shape[1:] != (4, 4) or len(T_wc) != len(names):
        raise ValueError(f"build_reconstruction: T_wc must be (N, 4, 4) with N = {len(names)} names, got {T_wc.shape}")
    rec = pycolmap.Reconstruction()
    camera = colmap_camera(K, size_hw)
    rec.add_camera_with_trivial_rig(camera)
    for image_id, (name, T) in enumerate(zip(names, T_wc, strict=True), start=1):
        R_wc, t_wc = T[:3, :3], T[:3, 3]
        # The inverse of a rigid transform, written out so a slightly non-orthonormal R from PnP stays consistent.
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R_wc.T), -R_wc.T @ t_wc)
        image = pycolmap.Image(name=str(name), camera_id=camera.camera_id, image_id=image_id)
        rec.add_image_with_trivial_frame(image, cam_from_world)
    if xyz is not None:
        xyz = np.asarray(xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"build_reconstruction: xyz must be (P, 3), got {xyz.shape}")
        cols = np.full(xyz.shape, 128, np.uint8) if rgb is None else np.asarray(rgb, dtype=np.uint8)
        if cols.shape != xyz.shape:
            raise ValueError(f"build_reconstruction: rgb must be (P, 3) like xyz {xyz.shape}, got {cols.shape}")
        track = pycolmap.Track()
        for p, c in zip(tqdm(xyz, desc="colmap points", unit="pt", leave=False), cols, strict=True):
            rec.add_point3D(p, track, c)
    return rec


def write_colmap(
    sparse_dir: str | Path,
    K: np.ndarray,
    size_hw: tuple[int, int],
    T_wc: np.ndarray,
    names: Sequence[str],
    xyz: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
    binary: bool = True,
    text: bool = False,
) -> Path:
    """Write a COLMAP sparse model (e.g. `<out>/colmap/sparse/0`); see `build_reconstruction` for the arguments.

    Args:
        sparse_dir: the model folder (created).
        binary: write cameras.bin, images.bin, points3D.bin, rigs.bin, frames.bin.
        text: also (or instead) write the .txt files.

    Returns:
        `sparse_dir`.
    """
    if not (binary or text):
        raise ValueError("write_colmap: binary and text are both off; nothing to write")
    sparse_dir = Path(sparse_dir)
    rec = build_reconstruction(K, size_hw, T_wc, names, xyz, rgb)
    # Written beside the final folder and renamed, so an interrupted export never leaves a half model under it.
    partial = sparse_dir.with_name(sparse_dir.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    if binary:
        rec.write_binary(str(partial))
    if text:
        rec.write_text(str(partial))
    if sparse_dir.exists():
        shutil.rmtree(sparse_dir)
    os.replace(partial, sparse_dir)
    logger.info("COLMAP model with %d images and %d points in %s", rec.num_images(), rec.num_points3D(), sparse_dir)
    return sparse_dir
