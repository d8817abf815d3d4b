"""The criterion's camera estimate (no calibration) is made about its `principal_point`, the network's convention."""

import pytest
import torch
from _loss_scene import default_cameras, make_scene

from endo3r.losses import Criterion, depth_loss, flow_loss


@pytest.fixture(scope="module")
def scene():
    return make_scene(default_cameras(3))  # a camera with its principal point at (W/2, H/2)


def test_l_dflow_and_l_dep_estimate_K_about_the_criterions_principal_point(scene):
    pts = scene["pts"].float()
    _, T, H, W, _ = pts.shape
    sup = torch.tensor([True])
    batch = {
        "K": torch.zeros(1, 3, 3),  # no calibration: both terms estimate K from frame 0's pointmap
        "flow_fwd": scene["flow"].float(),
        "flow_valid": scene["flow_valid"],
        "depth_pseudo": 1.0 / scene["depth"].float(),
        "depth_pseudo_valid": torch.ones(1, T, H, W, dtype=torch.bool),
        "sup": {"flow": sup, "depth": sup, "conf": torch.tensor([False])},
    }
    got = {}
    for pp in ("half_size", "pixel_centre"):
        _, d = Criterion({"conf": 0}, principal_point=pp)({"pts3d_world": pts, "conf": torch.ones(1, T, H, W)}, batch)
        flow, _ = flow_loss(pts, batch["flow_fwd"], batch["flow_valid"], sup, K=batch["K"], principal_point=pp)
        depth, _ = depth_loss(pts, batch["depth_pseudo"], batch["depth_pseudo_valid"], sup, principal_point=pp)
        assert float(d["flow"]) == float(flow) and float(d["depth"]) == float(depth), pp
        got[pp] = float(flow)
    # the exact pointmaps cost next to nothing about the camera's own principal point, 20x more half a pixel off
    assert got["pixel_centre"] > 10 * got["half_size"], got
    with pytest.raises(ValueError, match=r"principal_point='W/2'"):
        Criterion(principal_point="W/2")


def test_the_criterion_has_no_convention_of_its_own():
    # one source, the network's ModelConfig (through build_criterion): a default here once trained a half_size
    # network's losses about the pixel centre whenever a caller forgot to pass it
    with pytest.raises(TypeError, match=r"required keyword-only argument: 'principal_point'"):
        Criterion({"conf": 1.0})
    with pytest.raises(TypeError, match=r"positional arguments but 3 were given"):  # keyword only: named at the call
        Criterion({"conf": 1.0}, "half_size")
