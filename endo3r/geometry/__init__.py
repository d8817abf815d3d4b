"""Pure geometry functions: cameras, focal estimation, PnP, epipolar (Sampson) distance, alignment, depth."""

from endo3r.geometry.align import fit_scale, fit_scale_shift, sim3_matrix, umeyama_sim3
from endo3r.geometry.camera import (
    apply_K,
    depth_to_pts3d_cam,
    invert_T,
    pixel_grid,
    project,
    project_world,
    rescale_K,
    transform_points,
    unproject,
)
from endo3r.geometry.depth import depth_from_pointmap
from endo3r.geometry.epipolar import (
    essential_from_poses,
    fundamental_from_poses,
    relative_pose,
    sampson_distance,
    skew,
)
from endo3r.geometry.focal import estimate_focal, focal_base
from endo3r.geometry.pnp import solve_pnp, solve_pnp_pointmap

__all__ = [
    "apply_K",
    "depth_from_pointmap",
    "depth_to_pts3d_cam",
    "essential_from_poses",
    "estimate_focal",
    "fit_scale",
    "fit_scale_shift",
    "focal_base",
    "fundamental_from_poses",
    "invert_T",
    "pixel_grid",
    "project",
    "project_world",
    "relative_pose",
    "rescale_K",
    "sampson_distance",
    "sim3_matrix",
    "skew",
    "solve_pnp",
    "solve_pnp_pointmap",
    "transform_points",
    "umeyama_sim3",
    "unproject",
]
