"""The TorchScript stereo backend's input range: `input_scale` feeds a forward that normalises 0..255 itself
(RAFT-Stereo / IGEV compute 2 * (x / 255) - 1) the range it expects; the default keeps the [0, 1] input bit for bit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from endo3r.backends.stereo_depth import make_stereo_backend
from pipeline.keys import to_jsonable
from stages import stereo_depth

H, W = 24, 40
FOCAL, BASELINE = 100.0, 5.0
MAX_DISP = 8.0


class NormalisesItself(torch.nn.Module):
    """RAFT-Stereo-like input handling: 2 * (x / 255) - 1 first. Its 'disparity' is read off the normalised red
    channel, 0 px at x = -1 up to MAX_DISP px at x = +1, so it is the true one only for 0..255 inputs."""

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        x = 2.0 * (left / 255.0) - 1.0
        return (x[:, :1] + 1.0) * 4.0 + 0.0 * right[:, :1]  # MAX_DISP / 2


class RedChannel(torch.nn.Module):
    """Returns the red channel of its left input unchanged, to see exactly what the backend fed it."""

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return left[:, :1] + 0.0 * right[:, :1]


def _save(tmp_path_factory, net: torch.nn.Module, name: str) -> str:
    path = tmp_path_factory.mktemp("net") / name
    torch.jit.save(torch.jit.script(net), str(path))
    return str(path)


@pytest.fixture(scope="module")
def normalising_net(tmp_path_factory) -> str:
    return _save(tmp_path_factory, NormalisesItself(), "normalises.pt")


@pytest.fixture(scope="module")
def red_net(tmp_path_factory) -> str:
    return _save(tmp_path_factory, RedChannel(), "red.pt")


def _frame() -> tuple[np.ndarray, np.ndarray]:
    """A left view whose red channel sweeps 64..255 and the disparity (px) it encodes for `NormalisesItself`."""
    red = np.linspace(64, 255, W).round().astype(np.uint8)
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = red[None, :]
    img[..., 1] = 90
    return img, np.broadcast_to(red[None, :].astype(np.float64) / 255.0 * MAX_DISP, (H, W))


def test_a_forward_normalising_0_255_gets_garbage_at_scale_1_and_the_truth_at_255(normalising_net):
    img, disp_gt = _frame()
    be = make_stereo_backend("torchscript", weights=normalising_net, pad_multiple=8)
    # [0, 1] into 2 * (x / 255) - 1: the network sees [-1, -0.992], every disparity 255x too small (float32
    # cancellation in x + 1 near -1 costs a few 1e-5 relative), and nothing raises: every depth is out of range
    np.testing.assert_allclose(be.disparity(img, img), disp_gt / 255.0, rtol=1e-3)
    assert not be(img, img, FOCAL, BASELINE).valid.any()

    be = make_stereo_backend("torchscript", weights=normalising_net, pad_multiple=8, input_scale=255.0)
    res = be(img, img, FOCAL, BASELINE)
    np.testing.assert_allclose(res.disparity, disp_gt, rtol=1e-5)
    assert res.valid.all()
    np.testing.assert_allclose(res.depth_mm, FOCAL * BASELINE / disp_gt, rtol=1e-5)


def test_the_default_feeds_exactly_the_old_x_over_255_and_255_feeds_the_raw_values(red_net):
    img, _ = _frame()
    red = torch.from_numpy(img[..., 0].copy()).float()
    fed = make_stereo_backend("torchscript", weights=red_net, pad_multiple=8).disparity(img, img)
    assert np.array_equal(fed, (red / 255.0).numpy())  # bit for bit: cached outputs of the default stay valid
    fed = make_stereo_backend("torchscript", weights=red_net, pad_multiple=8, input_scale=255).disparity(img, img)
    assert np.array_equal(fed, red.numpy())


@pytest.mark.parametrize("bad", [0, -255.0, float("nan"), float("inf"), "255", True])
def test_a_bad_input_scale_names_the_config_key(red_net, bad):
    with pytest.raises(
        ValueError, match=r"stages\.stereo_depth\.params\.torchscript\.input_scale must be a number > 0"
    ):
        make_stereo_backend("torchscript", weights=red_net, input_scale=bad)


def test_the_stage_param_reaches_the_backend_and_the_cache_key(red_net):
    params = stereo_depth.Params(backend="torchscript", torchscript=stereo_depth.TorchScriptParams(weights=red_net))
    raft = replace(params, torchscript=replace(params.torchscript, input_scale=255.0))
    assert stereo_depth.build_backend(params, stereo_depth.Runtime()).params.input_scale == 1.0
    assert stereo_depth.build_backend(raft, stereo_depth.Runtime()).params.input_scale == 255.0
    # params enter the key through their JSON form, so the two settings can never share a cache folder
    assert to_jsonable(params)["torchscript"]["input_scale"] == 1.0
    assert to_jsonable(raft)["torchscript"]["input_scale"] == 255.0
