"""Write a reconstruction as a nerfstudio `transforms.json` (the format its `nerfstudio-data` parser reads).

Conventions converted to (nerfstudio's "Data conventions" page and its dataparser):
- `transform_matrix` is camera-to-world with OpenGL/Blender camera axes (x right, y up, z back): our OpenCV
  `T_wc @ diag(1, -1, -1, 1)`. The world frame is kept (the first camera's); nerfstudio re-orients and re-centres
  the poses itself (`orientation_method`, `center_method`, `auto_scale_poses`).
- nerfstudio casts the ray of pixel (i, j) through (j + 0.5, i + 0.5) with the given cx, cy, i.e. the centre of the
  top-left pixel is (0.5, 0.5); ours is (0, 0), so cx, cy gain half a pixel.
- Depth: nerfstudio multiplies a depth image by `depth_unit_scale_factor` and then by the scale it applied to the
  camera positions, so the factor must turn PNG values into the units of `transform_matrix` (model units here):
  1 / depth_png_scale. nerfstudio's own parser takes this factor from its config
  (`--pipeline.datamanager.dataparser.depth-unit-scale-factor`, default 1e-3), not from the file; it is written
  here as well so the file is self-describing (and for parsers that read it). The PNGs hold z-depth, 0 = invalid.
- `ply_file_path`: the initial points of splatfacto, in the same world frame as the poses.
- `mask_path` (per frame): a single-channel PNG of the image's size; nerfstudio keeps the pixels where it is
  non-zero (255 here) and ignores those where it is 0 (the scope's black surround).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from endo3r.export.staging import check_file_target

logger = logging.getLogger(__name__)

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplied onto an OpenCV camera-to-world, gives the OpenGL camera-to-world (flips the y and z axes)."""

NERFSTUDIO_PIXEL_OFFSET = 0.5
"""nerfstudio's pixel coordinate of the top-left pixel's centre (ours is 0)."""


def transforms_dict(
    K: np.ndarray,
    size_hw: tuple[int, int],
    T_wc: np.ndarray,
    image_paths: Sequence[str],
    depth_paths: Sequence[str] | None = None,
    depth_png_scale: float | None = None,
    ply_path: str | None = None,
    mask_paths: Sequence[str] | None = None,
) -> dict:
    """The transforms.json content.

    Args:
        K: (3, 3) intrinsics (pixel centres at integers) at the image size.
        size_hw: (H, W) of the images.
        T_wc: (N, 4, 4) camera-to-world per frame (OpenCV axes).
        image_paths: N image paths relative to the folder of transforms.json.
        depth_paths: optional N uint16 depth PNG paths (relative likewise), `depth = png / depth_png_scale`.
        depth_png_scale: PNG value per model unit; required with `depth_paths`.
        ply_path: optional point cloud path (relative likewise).
        mask_paths: optional N mask PNG paths (relative likewise; 0 = ignore the pixel, 255 = keep it).

    Returns:
        A JSON-serialisable dict.
    """
    K = np.asarray(K, dtype=np.float64)
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"transforms_dict: K must be (3, 3), got {K.shape}")
    if T_wc.ndim != 3 or T_wc.shape[1:] != (4, 4) or len(T_wc) != len(image_paths):
        raise ValueError(
            f"transforms_dict: T_wc must be (N, 4, 4) with N = {len(image_paths)} images, got {T_wc.shape}"
        )
    if depth_paths is not None:
        if len(depth_paths) != len(image_paths):
            raise ValueError(f"transforms_dict: {len(depth_paths)} depth paths for {len(image_paths)} images")
        if depth_png_scale is None or not depth_png_scale > 0:
            raise ValueError(f"transforms_dict: depth_paths need a positive depth_png_scale, got {depth_png_scale}")
    if mask_paths is not None and len(mask_paths) != len(image_paths):
        raise ValueError(f"transforms_dict: {len(mask_paths)} mask paths for {len(image_paths)} images")
    h, w = (int(v) for v in size_hw)
    out: dict = {
        "camera_model": "OPENCV",
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2]) + NERFSTUDIO_PIXEL_OFFSET,
        "cy": float(K[1, 2]) + NERFSTUDIO_PIXEL_OFFSET,
        "w": w,
        "h": h,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
    }
    if depth_paths is not None:
        out["depth_unit_scale_factor"] = 1.0 / float(depth_png_scale)
    if ply_path is not None:
        out["ply_file_path"] = str(ply_path)
    frames = []
    for i, (path, T) in enumerate(zip(image_paths, T_wc, strict=True)):
        frame = {"file_path": str(path), "transform_matrix": (T @ OPENCV_TO_OPENGL).tolist()}
        if depth_paths is not None:
            frame["depth_file_path"] = str(depth_paths[i])
        if mask_paths is not None:
            frame["mask_path"] = str(mask_paths[i])
        frames.append(frame)
    out["frames"] = frames
    return out


def write_transforms(path: str | Path, content: dict) -> Path:
    """Write `content` (from `transforms_dict`) as JSON, atomically (temporary name, fsync, rename).

    Raises:
        ValueError: `content` holds NaN or infinity (not JSON: nerfstudio's parser would take it as a camera), or
            `path` is a folder, a FIFO or the like (the rename would replace it), naming `path`; nothing is written.
    """
    path = Path(path)
    check_file_target(path, "the nerfstudio transforms.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        text = json.dumps(content, indent=2, allow_nan=False)
    except ValueError as err:
        raise ValueError(f"{path}: not written: its content holds a non-finite value (NaN / inf) ({err})") from err
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    logger.info("nerfstudio transforms.json with %d frames: %s", len(content["frames"]), path)
    return path
