"""Undistortion of a raw lens image to a pinhole view: `cv2.remap` maps for any lens model a sequence carries.

Two lens models reach `rectify` (`Sequence.raw_camera()`): Scaramuzza's omnidirectional camera (C3VD;
`endo3r.backends.omni`) and COLMAP's distorted cameras (Endomapper: OPENCV_FISHEYE, SIMPLE_RADIAL, RADIAL, OPENCV,
FULL_OPENCV, FOV, THIN_PRISM_FISHEYE, ...). `undistort_maps` dispatches on the model; both give maps from a pinhole
view with the same camera centre and axes, so z-depth and `T_wc` carry over unchanged.

COLMAP cameras are evaluated with pycolmap's own `Camera.img_from_cam` / `cam_from_img` rather than OpenCV's
`cv2.fisheye.initUndistortRectifyMap` / `cv2.initUndistortRectifyMap`: COLMAP knows every model its files can name
(OpenCV has no FOV, RADIAL_FISHEYE or THIN_PRISM_FISHEYE, and its parameter order differs for some), so there is no
hand-written parameter translation to get wrong. Pixel convention: COLMAP puts the centre of the top-left pixel at
(0.5, 0.5), OpenCV (and this project) at (0, 0); the shift is applied on the way in and out.

Validity of a pinhole pixel: its ray projects to a finite raw pixel inside the raw image, and back-projecting that
pixel gives the ray again (within `roundtrip_tol_px`, in pinhole pixels). The second check drops the region beyond a
distortion polynomial's fold-over, where the calibration fit no longer maps rays one-to-one.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from endo3r.backends import omni as omni_model

if TYPE_CHECKING:  # annotations only: endo3r.data imports the Endomapper adapter, which imports this module
    from endo3r.data.schema import ColmapCamera, OmniCamera

log = logging.getLogger(__name__)

__all__ = [
    "PINHOLE_MODELS",
    "colmap_camera_of",
    "colmap_pinhole_view",
    "colmap_project",
    "colmap_undistort_maps",
    "undistort_maps",
]

PINHOLE_MODELS = frozenset({"SIMPLE_PINHOLE", "PINHOLE"})
"""COLMAP models without distortion: their images are used as they are."""

_ROUNDTRIP_TOL_PX = 0.05


def colmap_camera_of(cam: ColmapCamera):
    """The `pycolmap.Camera` of `cam` (ValueError naming the model when pycolmap rejects it)."""
    import pycolmap  # heavy import, only when a COLMAP camera is used

    try:
        return pycolmap.Camera(model=cam.model, width=int(cam.width), height=int(cam.height), params=list(cam.params))
    except Exception as err:  # pycolmap raises plain ValueError / RuntimeError for unknown models or bad params
        raise ValueError(
            f"ColmapCamera: pycolmap cannot build model {cam.model!r} with {len(cam.params)} params ({err})"
        ) from err


def colmap_pinhole_view(cam: ColmapCamera) -> np.ndarray:
    """K (3, 3) of the pinhole view `rectify` undistorts a COLMAP camera's image to, at the raw image's size.

    Choice: the camera's own focal lengths and principal point (`calibration_matrix()`, shifted to OpenCV's pixel
    centres), the same width and height: the usual undistortion target for a fisheye. It keeps the image centre's
    scale, so the view equals the raw image near the optical axis. A barrel (fisheye) lens covers the whole view
    and its periphery beyond the view is dropped; a pincushion lens leaves border pixels without a source, which
    `undistort_maps` marks invalid (they end up outside `valid_area`).
    """
    K = np.asarray(colmap_camera_of(cam).calibration_matrix(), dtype=np.float64).copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def colmap_project(cam: ColmapCamera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points with the COLMAP model, in OpenCV pixel coordinates.

    Args:
        cam: the camera.
        points: (N, 3) points in OpenCV camera axes (COLMAP's axes are the same).

    Returns:
        pix: (N, 2) float64 (column, row), pixel centres at integers; NaN where the model gives none.
        valid: (N,) bool, in front of the camera with a finite projection.
    """
    return _project(colmap_camera_of(cam), points)


def _project(camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`colmap_project` with an already built `pycolmap.Camera` (building one is the costly part of a call)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    pix = np.asarray(camera.img_from_cam(pts), dtype=np.float64).reshape(-1, 2) - 0.5
    valid = np.isfinite(pix).all(axis=1) & (pts[:, 2] > 0)
    pix[~valid] = np.nan
    return pix, valid


def colmap_undistort_maps(
    cam: ColmapCamera, K_pinhole: np.ndarray, size: tuple[int, int], roundtrip_tol_px: float = _ROUNDTRIP_TOL_PX
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`cv2.remap` maps from a pinhole view (same camera centre and axes) to a COLMAP camera's raw image.

    Args:
        cam: the model of the raw image.
        K_pinhole: (3, 3) intrinsics of the pinhole view.
        size: (W, H) of the pinhole view.
        roundtrip_tol_px: largest pinhole-pixel distance between a ray and its raw pixel's back-projection.

    Returns:
        map_x, map_y: (H, W) float32 raw column / row sampled by each pinhole pixel (-1 where invalid, so
            `cv2.remap` with BORDER_CONSTANT gives 0 there).
        valid: (H, W) bool (see the module docstring).
    """
    w, h = int(size[0]), int(size[1])
    K = np.asarray(K_pinhole, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"colmap_undistort_maps: K_pinhole must be (3, 3), got {K.shape}")
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3) @ np.linalg.inv(K).T
    rays /= rays[:, 2:]
    camera = colmap_camera_of(cam)  # one pycolmap camera serves the projection and the back-projection
    pix, ok = _project(camera, rays)
    with np.errstate(invalid="ignore"):
        ok &= (pix[:, 0] >= 0) & (pix[:, 0] <= cam.width - 1) & (pix[:, 1] >= 0) & (pix[:, 1] <= cam.height - 1)
    # Back-projection of the raw pixel must give the ray again: beyond a fold-over it gives another one.
    back = np.full((len(rays), 2), np.nan)
    if ok.any():
        back[ok] = np.asarray(camera.cam_from_img(np.ascontiguousarray(pix[ok] + 0.5)), np.float64)
    err_px = np.linalg.norm((back - rays[:, :2]) * np.array([K[0, 0], K[1, 1]]), axis=1)
    with np.errstate(invalid="ignore"):
        ok &= err_px <= roundtrip_tol_px
    pix[~ok] = -1.0
    shape = (h, w)
    return pix[:, 0].reshape(shape).astype(np.float32), pix[:, 1].reshape(shape).astype(np.float32), ok.reshape(shape)


def undistort_maps(
    camera: OmniCamera | ColmapCamera, K_pinhole: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`cv2.remap` maps (map_x, map_y float32 (H, W), valid bool (H, W)) from the pinhole view `K_pinhole` of
    size (W, H) to the raw image of `camera`, whichever lens model it is."""
    from endo3r.data.schema import ColmapCamera, OmniCamera  # at call time: see the import note above

    if isinstance(camera, OmniCamera):
        return omni_model.undistort_maps(camera, K_pinhole, size)
    if isinstance(camera, ColmapCamera):
        return colmap_undistort_maps(camera, K_pinhole, size)
    raise ValueError(
        f"undistort_maps: unsupported camera model {type(camera).__name__}; expected OmniCamera or ColmapCamera"
    )
