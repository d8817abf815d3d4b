"""The TorchScript stereo backend's sign convention: RAFT-Stereo-style output (x-flow = -disparity) stops with an
error naming `disparity_sign`, and `disparity_sign=-1` turns it into the right depth."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from endo3r.backends.h5io import FramesH5, FramesH5Writer
from endo3r.backends.stereo_depth import check_disparity_sign, make_stereo_backend
from pipeline import UnitContext
from pipeline.stage import UpstreamUnit
from stages import stereo_depth

LOG = logging.getLogger("test")
H, W = 40, 56
FOCAL, BASELINE = 100.0, 5.0


class ConstantFlow(torch.nn.Module):
    """x-flow from left to right of a fronto-parallel plane at disparity 8 px: -8 everywhere (RAFT-Stereo's sign)."""

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return -8.0 * torch.ones_like(left[:, :1]) + 0.0 * right[:, :1]


@pytest.fixture(scope="module")
def flow_net(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("net") / "flow_like.pt"
    torch.jit.save(torch.jit.script(ConstantFlow()), str(path))
    return str(path)


def test_negative_output_is_an_error_naming_the_option(flow_net):
    be = make_stereo_backend("torchscript", weights=flow_net, pad_multiple=8)
    img = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(ValueError, match=r"100% .* negative.*torchscript\.disparity_sign=-1 \(it is 1\)"):
        be(img, img, FOCAL, BASELINE)


def test_disparity_sign_minus_one_gives_the_plane_depth(flow_net):
    be = make_stereo_backend("torchscript", weights=flow_net, pad_multiple=8, disparity_sign=-1)
    img = np.zeros((H, W, 3), np.uint8)
    res = be(img, img, FOCAL, BASELINE)
    assert res.valid.all()
    np.testing.assert_allclose(res.depth_mm, FOCAL * BASELINE / 8.0, rtol=1e-6)
    np.testing.assert_allclose(res.disparity, 8.0)


def test_invalid_sign_value(flow_net):
    with pytest.raises(ValueError, match=r"stereo_depth\.torchscript\.disparity_sign must be 1 or -1, got 0"):
        make_stereo_backend("torchscript", weights=flow_net, disparity_sign=0)


def test_sign_check_ignores_noise_and_a_minority_of_negatives():
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 0.1, (H, W))  # a blank view: tiny values of either sign say nothing
    check_disparity_sign(noise, None, "x")
    d = np.full((H, W), 6.0)
    d[:, : W // 3] = -6.0  # a third negative (mismatches): a hard frame, not the other convention
    check_disparity_sign(d, None, "x")
    d[:, : 2 * W // 3] = -6.0
    with pytest.raises(ValueError, match=rf"x: {(2 * W // 3) / W:.0%} of"):
        check_disparity_sign(d, None, "x")
    # Only pixels inside the mask count.
    check_disparity_sign(d, np.broadcast_to(np.arange(W) >= 2 * W // 3, (H, W)), "x")


def test_stage_stops_with_the_config_key(flow_net, tmp_path):
    rect_dir = tmp_path / "rect"
    rect_dir.mkdir()
    img = np.zeros((1, H, W, 3), np.uint8)
    with FramesH5Writer(rect_dir / "rectify.h5") as out:
        out.append("left", img)
        out.append("right", img)
        out.append("valid_area", np.ones((1, H, W), bool))
        out.attrs.update(K=np.array([[FOCAL, 0, W / 2], [0, FOCAL, H / 2], [0, 0, 1]]), baseline_mm=BASELINE)
    up = UpstreamUnit(dir=rect_dir, files={"rectify.h5": rect_dir / "rectify.h5"}, info={})

    def run(sign: int):
        params = stereo_depth.Params(
            backend="torchscript",
            torchscript=stereo_depth.TorchScriptParams(weights=flow_net, pad_multiple=8, disparity_sign=sign),
        )
        out = tmp_path / f"out{sign}"
        out.mkdir()
        ctx = UnitContext("test", "u", params, stereo_depth.Runtime(threads=1), out, {"rectify": up, "raw": None}, LOG)
        return stereo_depth.run_unit(ctx), out

    with pytest.raises(ValueError, match=r"stages\.stereo_depth\.params\.torchscript\.disparity_sign=-1"):
        run(1)
    info, out = run(-1)
    assert info["valid_fraction"] == 1.0
    np.testing.assert_allclose(FramesH5(out / "stereo_depth.h5").read("depth_stereo", 0), FOCAL * BASELINE / 8.0)
