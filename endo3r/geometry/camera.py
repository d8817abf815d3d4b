"""Pinhole camera helpers: pixel grids, projection, unprojection, rigid transforms, rescaling `K`.

Conventions (the project's): OpenCV axes (x right, y down, z forward), millimetres, `T_wc` maps camera to world
coordinates and `T_cw` is its inverse. Pixel centres sit at integer coordinates: pixel (row v, column u) is at
(u, v), so the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5] and its centre is ((W - 1)/2, (H - 1)/2). This
matches OpenCV's `projectPoints`. The DUSt3R family puts an uncalibrated principal point at (W/2, H/2) instead,
half a pixel off that centre: `PRINCIPAL_POINTS` names both conventions.

All functions are differentiable torch code and broadcast over leading dimensions.
"""

from __future__ import annotations

import torch

__all__ = [
    "HALF_SIZE",
    "PIXEL_CENTRE",
    "UNRECORDED_PRINCIPAL_POINT",
    "PRINCIPAL_POINTS",
    "check_principal_point",
    "principal_point_xy",
    "pixel_grid",
    "apply_K",
    "project",
    "unproject",
    "depth_to_pts3d_cam",
    "transform_points",
    "invert_T",
    "project_world",
    "rescale_K",
]


PIXEL_CENTRE = "pixel_centre"
"""Principal point ((W - 1)/2, (H - 1)/2): the exact image centre with pixel centres at integers, the pixel-coordinate
convention this project's cameras share (synthetic generator, rectification, `fit_image`, the training GT). Those
cameras are not centred on it (the generator draws cx = (w - 1)/2 + U(-2, 2) px; rectification's comes from
cv2.stereoRectify); in their coordinates W/2 is half a pixel right of the centre."""
HALF_SIZE = "half_size"
"""Principal point (W/2, H/2): DUSt3R's `estimate_focal_knowing_depth` and the released Spann3R / Endo3R code."""
PRINCIPAL_POINTS = (PIXEL_CENTRE, HALF_SIZE)
"""Where the principal point of a camera estimated from a pointmap sits (`ModelConfig.principal_point`)."""
UNRECORDED_PRINCIPAL_POINT = HALF_SIZE
"""The one fallback: the convention of a network whose config names none (a checkpoint that records no config,
as the public ones; a config recorded before `ModelConfig.principal_point` existed; a stand-in network without
the field). Every such network was trained, or is read, about (W/2, H/2); a `ModelConfig` always names its own."""


def check_principal_point(value, where: str) -> str:
    """`value`, refused unless it names one of `PRINCIPAL_POINTS`.

    Args:
        value: the convention given.
        where: what gave it, as the message starts: a config key ("model.principal_point"), or a file and its key.

    Raises:
        ValueError: "<where>=<value!r>: expected one of [...]".
    """
    if value not in PRINCIPAL_POINTS:
        raise ValueError(f"{where}={value!r}: expected one of {list(PRINCIPAL_POINTS)}")
    return value


def principal_point_xy(convention: str, H: int, W: int) -> tuple[float, float]:
    """(cx, cy) in pixels of an H x W image under `convention` (one of `PRINCIPAL_POINTS`).

    Raises:
        ValueError: an unknown convention, naming the valid ones.
    """
    if check_principal_point(convention, "principal_point") == PIXEL_CENTRE:
        return (W - 1) / 2.0, (H - 1) / 2.0
    return W / 2.0, H / 2.0


def pixel_grid(H: int, W: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Pixel-centre coordinates of an image.

    Args:
        H: image height in pixels.
        W: image width in pixels.

    Returns:
        (H, W, 2) tensor; [..., 0] is the column u, [..., 1] the row v.
    """
    v, u = torch.meshgrid(
        torch.arange(H, device=device, dtype=dtype), torch.arange(W, device=device, dtype=dtype), indexing="ij"
    )
    return torch.stack([u, v], dim=-1)


def _check_K(K: torch.Tensor) -> None:
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (..., 3, 3), got {tuple(K.shape)}")


def _batched_K(K: torch.Tensor, pts: torch.Tensor, n_point_dims: int) -> torch.Tensor:
    """View K so that it broadcasts against `pts`'s leading dims, skipping `n_point_dims` spatial dims."""
    _check_K(K)
    if K.ndim == 2:
        return K
    # K (B, 3, 3) with pts (B, H, W, c): insert singleton dims for the spatial axes
    return K.reshape(K.shape[:-2] + (1,) * n_point_dims + (3, 3))


def apply_K(xy_norm: torch.Tensor, K: torch.Tensor, n_point_dims: int = 0) -> torch.Tensor:
    """Normalised image coordinates (x/z, y/z) to pixels.

    Args:
        xy_norm: (..., 2) normalised coordinates.
        K: (3, 3) or (B, 3, 3) where B matches the first dim of `xy_norm`.
        n_point_dims: number of dims of `xy_norm` between B and the last one (e.g. 2 for (B, H, W, 2)).

    Returns:
        (..., 2) pixel coordinates.
    """
    Kb = _batched_K(K, xy_norm, n_point_dims)
    u = Kb[..., 0, 0] * xy_norm[..., 0] + Kb[..., 0, 1] * xy_norm[..., 1] + Kb[..., 0, 2]
    v = Kb[..., 1, 1] * xy_norm[..., 1] + Kb[..., 1, 2]
    return torch.stack([u, v], dim=-1)


def project(pts_cam: torch.Tensor, K: torch.Tensor, n_point_dims: int | None = None, eps: float = 1e-8) -> torch.Tensor:
    """Project camera-frame points to pixels.

    Args:
        pts_cam: (..., 3) points in camera coordinates (mm), z > 0 in front of the camera.
        K: (3, 3), or (B, 3, 3) with B the first dim of `pts_cam`.
        n_point_dims: dims between B and the coordinate axis; default: all dims after the first when K is batched.
        eps: |z| floor that keeps points on the camera plane finite (their pixel is meaningless).

    Returns:
        (..., 2) pixel coordinates (u, v).
    """
    if pts_cam.shape[-1] != 3:
        raise ValueError(f"pts_cam must have shape (..., 3), got {tuple(pts_cam.shape)}")
    if n_point_dims is None:
        n_point_dims = max(pts_cam.ndim - 2, 0) if K.ndim == 3 else 0
    z = pts_cam[..., 2]
    z = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    xy = pts_cam[..., :2] / z.unsqueeze(-1)
    return apply_K(xy, K, n_point_dims)


def unproject(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, n_point_dims: int | None = None) -> torch.Tensor:
    """Lift pixels with z-depth to camera-frame points.

    Args:
        uv: (..., 2) pixel coordinates.
        depth: (...) z-depth (mm), same leading shape as `uv`.
        K: (3, 3), or (B, 3, 3) with B the first dim of `uv`.
        n_point_dims: dims between B and the coordinate axis; default: all dims after the first when K is batched.

    Returns:
        (..., 3) camera-frame points; `project(unproject(uv, d, K), K) == uv`.
    """
    if uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape (..., 2), got {tuple(uv.shape)}")
    if n_point_dims is None:
        n_point_dims = max(uv.ndim - 2, 0) if K.ndim == 3 else 0
    Kb = _batched_K(K, uv, n_point_dims)
    fx, fy, cx, cy, skew = Kb[..., 0, 0], Kb[..., 1, 1], Kb[..., 0, 2], Kb[..., 1, 2], Kb[..., 0, 1]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return torch.stack([x * depth, y * depth, depth], dim=-1)


def depth_to_pts3d_cam(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame pointmap from a depth map.

    Args:
        depth: (B, H, W) z-depth (mm).
        K: (3, 3) or (B, 3, 3).

    Returns:
        (B, H, W, 3) points in camera coordinates.
    """
    if depth.ndim != 3:
        raise ValueError(f"depth must have shape (B, H, W), got {tuple(depth.shape)}")
    B, H, W = depth.shape
    uv = pixel_grid(H, W, device=depth.device, dtype=depth.dtype).expand(B, H, W, 2)
    return unproject(uv, depth, K, n_point_dims=2)


def transform_points(T: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Apply a rigid (or similarity) 4x4 transform to points.

    Args:
        T: (4, 4) or (B, 4, 4).
        pts: (..., 3); when T is batched the first dim of `pts` is B.

    Returns:
        (..., 3) transformed points `R @ p + t`.
    """
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must have shape (..., 4, 4), got {tuple(T.shape)}")
    if T.ndim == 3:
        T = T.reshape(T.shape[:1] + (1,) * (pts.ndim - 2) + (4, 4))
    R, t = T[..., :3, :3], T[..., :3, 3]
    return torch.einsum("...ij,...j->...i", R, pts) + t


def invert_T(T: torch.Tensor) -> torch.Tensor:
    """Invert rigid transforms in closed form (R^T, -R^T t).

    Args:
        T: (..., 4, 4) rigid transforms.

    Returns:
        (..., 4, 4) inverses.
    """
    R, t = T[..., :3, :3], T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def project_world(pts_world: torch.Tensor, T_cw: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into a camera.

    Args:
        pts_world: (..., 3) world points; when T_cw/K are batched the first dim is B.
        T_cw: (4, 4) or (B, 4, 4) world-to-camera.
        K: (3, 3) or (B, 3, 3).

    Returns:
        uv (..., 2) pixels and z (...) depth in that camera.
    """
    pts_cam = transform_points(T_cw, pts_world)
    return project(pts_cam, K, n_point_dims=pts_world.ndim - 2 if K.ndim == 3 else 0), pts_cam[..., 2]


def rescale_K(K: torch.Tensor, src_size: tuple[int, int], dst_size: tuple[int, int]) -> torch.Tensor:
    """Intrinsics of an image resized from `src_size` to `dst_size` (both (W, H)), whole image, no crop.

    With pixel centres at integer coordinates a resize by s maps u to s * (u + 0.5) - 0.5, so
    fx' = s_x fx, cx' = s_x (cx + 0.5) - 0.5 (likewise for y); a plain `cx * s` would be off by (s - 1) / 2 px.

    Args:
        K: (..., 3, 3).
        src_size: (W, H) of the image K belongs to.
        dst_size: (W, H) of the resized image.

    Returns:
        (..., 3, 3) intrinsics at `dst_size`.
    """
    _check_K(K)
    (ws, hs), (wd, hd) = src_size, dst_size
    if min(ws, hs, wd, hd) <= 0:
        raise ValueError(f"image sizes must be positive, got src_size={src_size}, dst_size={dst_size}")
    sx, sy = wd / ws, hd / hs
    out = K.clone() if K.is_floating_point() else K.double()  # an integer K would truncate the scaled entries
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 0, 1] = K[..., 0, 1] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 2] = sx * (K[..., 0, 2] + 0.5) - 0.5
    out[..., 1, 2] = sy * (K[..., 1, 2] + 0.5) - 0.5
    return out
