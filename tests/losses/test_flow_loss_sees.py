"""What L_Dflow can and cannot see (flow_loss's docstring): X_i + S = X_j(u + O), so the residual is frame j's
reprojection error at the flow target under the camera fitted to (X_i, O). Depth along that camera's rays and a
single pixel's flow error are invisible; frame j off the rays and frame i's scale (it places camera j) are not."""

import pytest
import torch
from _loss_scene import FOCAL, PRINCIPAL_POINT, default_cameras, make_scene

from endo3r.losses import flow_loss

SUP = torch.ones(1, dtype=torch.bool)


@pytest.fixture(scope="module")
def clip():
    s = make_scene(default_cameras(2))
    s["base"] = _loss(s, s["pts"])
    return s


def _loss(s: dict, pts: torch.Tensor, flow: torch.Tensor | None = None) -> float:
    return flow_loss(
        pts, s["flow"] if flow is None else flow, s["flow_valid"], SUP, K=s["K"], principal_point=PRINCIPAL_POINT
    )[0].item()


def test_frame_j_deeper_along_its_own_rays_costs_nothing(clip):
    s = clip
    centre = s["T_wc"][0, 1, :3, 3]
    pts = s["pts"].clone()
    pts[:, 1] = centre + 1.5 * (pts[:, 1] - centre)  # a scale jump of frame 1 about its camera
    assert _loss(s, pts) == pytest.approx(s["base"], abs=1e-9)


def test_frame_j_off_its_rays_costs_about_f_dx_over_z(clip):
    s = clip
    pts = s["pts"].clone()
    pts[:, 1, ..., 0] += 1.0  # 1 mm sideways at ~100 mm depth with f = 30: ~0.3 px in u
    z = s["depth"][:, 1][s["flow_valid"][:, 0]].mean().item()
    assert _loss(s, pts) == pytest.approx(FOCAL * 1.0 / z, rel=0.15)


def test_frame_i_scale_is_seen_through_the_camera_it_fits_and_the_whole_clip_scale_is_not(clip):
    s = clip
    pts = s["pts"].clone()
    pts[:, 0] *= 1.5  # frame 0's camera is the world origin: its depth x 1.5
    assert _loss(s, pts) > 0.2
    assert _loss(s, 1.5 * s["pts"]) == pytest.approx(s["base"], abs=1e-9)


def test_one_pixels_wrong_flow_costs_only_through_the_camera_fit(clip):
    s = clip
    assert s["flow_valid"][0, 0, 10, 12]
    flow = s["flow"].clone()
    flow[0, 0, 0, 10, 12] += 3.0  # X_1 is read 3 px off, and a consistent X_1 projects back onto that same target
    n = int(s["flow_valid"].sum())
    assert abs(_loss(s, s["pts"], flow) - s["base"]) < 0.01 * 3.0 / n
