"""Write a reconstruction as a COLMAP sparse model (cameras, rigs, frames, images, points3D) through pycolmap.

COLMAP conventions this module converts to:
- Poses are stored as `cam_from_world` (world-to-camera, OpenCV axes), quaternion (qw, qx, qy, qz) + t.
- Pixel coordinates put the centre of the top-left pixel at (0.5, 0.5), while this project (like OpenCV) puts it at
  (0, 0); so the principal point gains half a pixel: cx_colmap = cx + 0.5, cy_colmap = cy + 0.5.
- One PINHOLE camera (fx, fy, cx, cy) shared by all images; COLMAP 4.x wants every image in a frame of a rig, so the
  camera gets a trivial rig and each image a trivial frame (what `pycolmap` builds for single-camera models).
- Image names are relative to the image folder that tools are pointed at (`<out>/images`).
- Masks (`--ImageReader.mask_path`): a folder holding `<image name>.png` per image (`colmap_mask_name`), same
  sub-path, grey 0 = no features there.

The points carry their colours and no tracks (the reconstruction has no 2D feature observations); Gaussian
splatting initialisers read only positions and colours. pycolmap writes the cameras, rigs, frames and images;
points3D.bin / points3D.txt are written here with numpy in COLMAP's documented layout, because pycolmap 4.2.1 adds
points only one at a time (`Reconstruction.add_point3D`, ~170k points/s: 12 s for a 2M-point cloud). The files are
the ones pycolmap writes for the same points (ids 1..P in the given order, error -1, empty tracks).
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from endo3r.export.staging import check_folder_target
from pipeline.progress import progress_bar

logger = logging.getLogger(__name__)

COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP pixel coordinate of the top-left pixel's centre (ours is 0)."""

POINT_ERROR_UNKNOWN = -1.0
"""The reprojection error COLMAP stores for a point without observations (what `add_point3D` leaves)."""

# One points3D.bin record with an empty track, packed: the documented little-endian layout
# (point3D_id uint64, xyz 3 x float64, rgb 3 x uint8, error float64, track_length uint64), 51 bytes.
_POINT3D_BIN = np.dtype(
    [("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)), ("error", "<f8"), ("track_length", "<u8")]
)
_TEXT_CHUNK = 1 << 16  # rows formatted per string operation: bounded memory, few Python-level calls


def colmap_mask_name(image_name: str) -> str:
    """The mask file COLMAP's feature extractor reads for `image_name` under `--ImageReader.mask_path`: the image's
    own name (sub-path included) with ".png" added (`000000.png` -> `000000.png.png`); 0 there means no features."""
    return f"{image_name}.png"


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


def _points(xyz: np.ndarray, rgb: np.ndarray | None, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Validated (P, 3) float64 positions and (P, 3) uint8 colours (grey when `rgb` is None)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"{where}: xyz must be (P, 3), got {xyz.shape}")
    bad = ~np.isfinite(xyz).all(1)
    if bad.any():  # COLMAP reads a NaN / inf point without complaint; the tools downstream (splatting) do not
        raise ValueError(
            f"{where}: {int(bad.sum())} of {len(xyz)} points have non-finite coordinates (e.g. row "
            f"{int(np.flatnonzero(bad)[0])}: {xyz[bad][0].tolist()}); expected finite positions only"
        )
    cols = np.full(xyz.shape, 128, np.uint8) if rgb is None else np.asarray(rgb)
    if cols.shape != xyz.shape:
        raise ValueError(f"{where}: rgb must be (P, 3) like xyz {xyz.shape}, got {cols.shape}")
    if cols.dtype != np.uint8:
        if cols.size and (cols.min() < 0 or cols.max() > 255):
            raise ValueError(f"{where}: rgb must hold 0..255 colours, got values in [{cols.min()}, {cols.max()}]")
        cols = cols.astype(np.uint8)
    return xyz, cols


def build_reconstruction(
    K: np.ndarray,
    size_hw: tuple[int, int],
    T_wc: np.ndarray,
    names: Sequence[str],
    xyz: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
) -> pycolmap.Reconstruction:
    """A `pycolmap.Reconstruction` with one camera, one registered image per pose and (optionally) the points.

    Adding points here goes through `add_point3D` one point at a time (~170k points/s); `write_colmap` leaves them
    out and writes points3D itself. Pass `xyz` only when the points are needed in memory (or as the reference the
    fast writer is checked against).

    Args:
        K: (3, 3) intrinsics (pixel centres at integers) at the image size.
        size_hw: (H, W) of the images.
        T_wc: (N, 4, 4) camera-to-world per image (OpenCV axes).
        names: N image names relative to the image folder.
        xyz: optional (P, 3) world points.
        rgb: optional (P, 3) uint8 colours of the points (grey when None).

    Returns:
        The reconstruction; image ids are 1..N and point ids 1..P in the order given.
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
        xyz, cols = _points(xyz, rgb, "build_reconstruction")
        track = pycolmap.Track()
        for p, c in zip(progress_bar(xyz, desc="colmap points", unit="pt", leave=False), cols, strict=True):
            rec.add_point3D(p, track, c)
    return rec


def write_points3D_binary(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> Path:
    """Write points3D.bin: points with ids 1..P, error -1 and empty tracks, in COLMAP's binary layout.

    Layout (little-endian): uint64 count, then per point uint64 point3D_id, 3 x float64 xyz, 3 x uint8 rgb, float64
    error, uint64 track_length (0, so no (uint32 image_id, uint32 point2D_idx) pairs follow).

    Args:
        path: the file to write.
        xyz: (P, 3) world points.
        rgb: (P, 3) uint8 colours (grey when None).

    Returns:
        `path`.
    """
    xyz, cols = _points(xyz, rgb, f"write_points3D_binary({path})")
    rec = np.empty(len(xyz), _POINT3D_BIN)
    rec["id"] = np.arange(1, len(xyz) + 1, dtype=np.uint64)
    rec["xyz"], rec["rgb"] = xyz, cols
    rec["error"], rec["track_length"] = POINT_ERROR_UNKNOWN, 0
    path = Path(path)
    with open(path, "wb") as f:
        f.write(np.uint64(len(xyz)).astype("<u8").tobytes())
        f.write(rec.data)  # not rec.tofile: a full disk gives numpy's "N requested and M written", without errno
    return path


def write_points3D_text(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> Path:
    """Write points3D.txt as COLMAP does: the header, then `ID X Y Z R G B ERROR` and an empty track per line.

    Coordinates carry 17 significant digits (`%.17g`, COLMAP's precision), so they read back to the same float64.

    Args:
        path: the file to write.
        xyz: (P, 3) world points.
        rgb: (P, 3) uint8 colours (grey when None).

    Returns:
        `path`.
    """
    xyz, cols = _points(xyz, rgb, f"write_points3D_text({path})")
    n = len(xyz)
    path = Path(path)
    with open(path, "w") as f:
        f.write(
            "# 3D point list with one line of data per point:\n"
            "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
            f"# Number of points: {n}, mean track length: 0\n"
        )
        # One %-format of a repeated row template over a flat tuple per chunk: a Python call per chunk, not per row.
        row = "%d %.17g %.17g %.17g %d %d %d %.17g \n"
        ids = np.arange(1, n + 1, dtype=np.int64)
        for a in progress_bar(range(0, n, _TEXT_CHUNK), desc="points3D.txt", unit="chunk", leave=False):
            b = min(a + _TEXT_CHUNK, n)
            table = np.empty((b - a, 8), dtype=object)
            table[:, 0] = ids[a:b].tolist()
            table[:, 1:4] = xyz[a:b].tolist()
            table[:, 4:7] = cols[a:b].tolist()
            table[:, 7] = POINT_ERROR_UNKNOWN
            f.write(row * (b - a) % tuple(table.ravel().tolist()))
    return path


def _remove(path: Path) -> None:
    """Remove `path` whatever it is (a link itself, not where it points); nothing there is fine."""
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        path.unlink()
    else:
        shutil.rmtree(path, ignore_errors=True)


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

    pycolmap writes cameras, rigs, frames and images; the points (with `xyz`) are written by
    `write_points3D_binary` / `write_points3D_text`, the same bytes pycolmap writes for them. bench/export.py (2 CPU
    cores): binary 2M points 8.7 s -> 0.16 s; text ~1.4x faster (bound by formatting floats to 17 digits).

    Args:
        sparse_dir: the model folder (created; a previous model there is replaced whole).
        binary: write cameras.bin, images.bin, points3D.bin, rigs.bin, frames.bin.
        text: also (or instead) write the .txt files.

    Returns:
        `sparse_dir`.

    Raises:
        ValueError: `sparse_dir` or a folder above it is a file, a link or the like (named), checked before anything
            is written.
    """
    if not (binary or text):
        raise ValueError("write_colmap: binary and text are both off; nothing to write")
    sparse_dir = Path(sparse_dir)
    for above in reversed(sparse_dir.parents):  # the first one in the way is the one to name
        check_folder_target(above, f"the COLMAP model {sparse_dir}")
    check_folder_target(sparse_dir, f"the COLMAP model {sparse_dir}", link_ok=False)  # replaced by a rename
    if xyz is not None:
        xyz, rgb = _points(xyz, rgb, "write_colmap")
    n_points = 0 if xyz is None else len(xyz)
    rec = build_reconstruction(K, size_hw, T_wc, names)
    # Written beside the final folder and renamed, so an interrupted export never leaves a half model under it.
    partial = sparse_dir.with_name(sparse_dir.name + ".partial")
    _remove(partial)  # an interrupted export's, of whatever kind: the name is this function's own
    partial.mkdir(parents=True)
    try:
        if binary:
            rec.write_binary(str(partial))  # its points3D.bin (no points) is replaced below
            if xyz is not None:
                write_points3D_binary(partial / "points3D.bin", xyz, rgb)
        if text:
            rec.write_text(str(partial))
            if xyz is not None:
                write_points3D_text(partial / "points3D.txt", xyz, rgb)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)  # a half model is of no use, and on a full disk it holds the space
        raise
    if sparse_dir.exists():
        shutil.rmtree(sparse_dir)
    os.replace(partial, sparse_dir)
    logger.info("COLMAP model with %d images and %d points in %s", rec.num_images(), n_points, sparse_dir)
    return sparse_dir
