"""Stage `video_depth` on hand-made upstream files: the streamed, bounded-memory output equals the whole-sequence
computation (labels divided by the exact sequence median, stored as float16), for every backend, and no read or
network call grows with the sequence length."""

from __future__ import annotations

import logging
import sys
import types

import h5py
import numpy as np
import pytest

from endo3r.backends.h5io import FramesH5, FramesH5Writer
from endo3r.backends.video_depth import make_video_depth_backend
from pipeline import UnitContext, UpstreamUnit
from stages import video_depth as stage

H, W = 24, 32


def upstream(tmp_path, name: str, arrays: dict) -> UpstreamUnit:
    folder = tmp_path / name / "seq"
    with FramesH5Writer(folder / f"{name}.h5") as w:
        for k, v in arrays.items():
            w.append(k, v)
    return UpstreamUnit(dir=folder, files={f"{name}.h5": folder / f"{name}.h5"}, info={})


def clip(T: int, seed: int = 0):
    """A smooth textured video and a stereo depth (mm) with holes."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    frames = np.stack(
        [
            (127 + 100 * np.sin(xx / 3 + 0.2 * t)[..., None] * np.cos(yy / 4)[..., None] * [1, 0.8, 0.6])
            for t in range(T)
        ]
    ).astype(np.uint8)
    frames = np.clip(frames.astype(int) + rng.integers(-10, 10, frames.shape), 0, 255).astype(np.uint8)
    depth = (40 + 0.5 * xx + 0.3 * yy + 3 * np.arange(T)[:, None, None] + rng.random((T, H, W))).astype(np.float32)
    valid = rng.random((T, H, W)) > 0.15
    return frames, np.where(valid, depth, 0).astype(np.float32), valid


def run_stage(tmp_path, T: int, batch: int, backend: str, seed: int = 0, **params):
    frames, depth, valid = clip(T, seed)
    inputs = {"rectify": upstream(tmp_path, "rectify", {"left": frames})}
    if backend == "stereo":
        inputs["stereo_depth"] = upstream(tmp_path, "stereo_depth", {"depth_stereo": depth, "valid": valid})
    p = stage.Params(backend=backend)
    for group, values in params.items():
        for k, v in values.items():
            setattr(getattr(p, group), k, v)
    out_dir = tmp_path / "out" / "seq"
    out_dir.mkdir(parents=True)
    ctx = UnitContext(
        dataset="toy",
        unit="seq",
        params=p,
        runtime=stage.Runtime(batch_size=batch),
        out_dir=out_dir,
        inputs=inputs,
        log=logging.getLogger("test"),
    )
    info = stage.run_unit(ctx)
    assert [f.name for f in out_dir.iterdir()] == ["video_depth.h5"]  # the float32 temporary is gone
    with h5py.File(out_dir / "video_depth.h5") as f:
        assert f["depth_pseudo"].dtype == np.float16 and f["depth_pseudo"].chunks == (1, H, W)
        stored, stored_valid = f["depth_pseudo"][()], f["valid"][()]
    return frames, info, stored, stored_valid, inputs


def normalised(inv: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The label contract: inverse depth / its median over the whole sequence's valid pixels, as float16."""
    return (inv.astype(np.float32) / np.float32(np.median(inv[valid]))).astype(np.float16)


@pytest.fixture
def read_spy(monkeypatch):
    """Frames per FramesH5.read call (a whole-array read counts as its full length)."""
    sizes: list[int] = []
    original = FramesH5.read

    def spy(self, name, index=None):
        arr = original(self, name, index)
        sizes.append(self.length(name) if index is None else (len(arr) if isinstance(index, slice) else 1))
        return arr

    monkeypatch.setattr(FramesH5, "read", spy)
    return sizes


@pytest.mark.parametrize("T", [7, 20])
def test_stereo_labels_stream_and_equal_the_whole_sequence(tmp_path, read_spy, T):
    _, info, stored, stored_valid, inputs = run_stage(tmp_path, T, 3, "stereo")
    assert read_spy and max(read_spy) <= 3  # never more than batch_size frames at a time, at any T
    sd = FramesH5(inputs["stereo_depth"].files["stereo_depth.h5"])
    depth = sd.read("depth_stereo")  # the float16-stored stereo depth, as the stage sees it
    v = sd.read("valid") & (depth > 0)
    inv = np.where(v, 1.0 / np.where(v, depth, 1), 0).astype(np.float32)
    np.testing.assert_array_equal(stored_valid, v)
    np.testing.assert_array_equal(stored, normalised(inv, v))  # bit-identical to the whole-sequence labels
    assert abs(float(np.median(stored[v].astype(np.float32))) - 1) < 1e-3
    assert info == {"backend": "stereo", "n_frames": T, "valid_fraction": round(float(v.mean()), 4)}


@pytest.fixture(scope="module")
def tiny_da_dir(tmp_path_factory, save_tiny_depth_anything):
    path = tmp_path_factory.mktemp("da") / "tiny-depth-anything"
    save_tiny_depth_anything(path, image_size=28, head_gain=1e7)  # O(1) outputs keep the alignment fits conditioned
    return path


def reference_align(preds, valid, window):
    """Window alignment from its definition (lstsq onto the previous window - 1 aligned frames)."""
    out = preds.astype(np.float64).copy()
    for t in range(1, len(preds)):
        lo = max(0, t - window + 1)
        m = valid[lo:t] & valid[t][None]
        x = np.broadcast_to(preds[t], m.shape)[m]
        (s, b), *_ = np.linalg.lstsq(np.stack([x, np.ones_like(x)], 1), out[lo:t][m], rcond=None)
        out[t] = s * preds[t] + b
    return out


def test_depth_anything_streams_in_batches_and_equals_the_whole_sequence(tmp_path, read_spy, tiny_da_dir, monkeypatch):
    from transformers import DepthAnythingForDepthEstimation

    batches: list[int] = []
    forward = DepthAnythingForDepthEstimation.forward

    def spy(self, pixel_values, **kw):
        batches.append(len(pixel_values))
        return forward(self, pixel_values, **kw)

    monkeypatch.setattr(DepthAnythingForDepthEstimation, "forward", spy)
    da = {"model": str(tiny_da_dir), "input_size": 28, "align_window": 3}
    frames, info, stored, stored_valid, _ = run_stage(tmp_path, 9, 2, "depth_anything_v2", depth_anything_v2=da)
    assert max(batches) == 2 and max(read_spy) <= 2  # bounded by batch_size, not by the 9 frames
    raw = make_video_depth_backend("depth_anything_v2", model=str(tiny_da_dir), input_size=28).predict_frames(frames)
    v = np.isfinite(raw) & (raw > 0)
    ref = reference_align(raw, v, 3)
    v &= ref > 0
    np.testing.assert_array_equal(stored_valid, v)
    expected = normalised(np.where(v, ref, 0), v).astype(np.float32)
    np.testing.assert_allclose(stored.astype(np.float32), expected, rtol=2e-3, atol=1e-6)
    assert info["n_frames"] == 9 and info["valid_fraction"] > 0.5, info
    assert info["align_restarts"] == 0  # one steady view: the reference chain above never restarts


class FakeVDA:
    """Stands in for the Video Depth Anything package (not on PyPI): same class name, constructor and state dict
    loading; a 1x1 convolution plus a window-dependent term as the network."""

    @staticmethod
    def install(monkeypatch):
        import torch

        class VideoDepthAnything(torch.nn.Module):
            def __init__(self, encoder="vitl", features=256, out_channels=(256, 512, 1024, 1024)):
                super().__init__()
                self.proj = torch.nn.Conv2d(3, 1, 1)

            def forward(self, x):
                FakeVDA.shapes.append(tuple(x.shape))
                B, T = x.shape[:2]
                d = self.proj(x.flatten(0, 1)).unflatten(0, (B, T))[:, :, 0]
                return torch.relu(d * (1 + 0.3 * torch.tanh(x.mean())) + 2.0)

        pkg, mod = types.ModuleType("video_depth_anything"), types.ModuleType("video_depth_anything.video_depth")
        mod.VideoDepthAnything = VideoDepthAnything
        pkg.video_depth = mod
        monkeypatch.setitem(sys.modules, "video_depth_anything", pkg)
        monkeypatch.setitem(sys.modules, "video_depth_anything.video_depth", mod)
        FakeVDA.shapes = []
        return VideoDepthAnything

    shapes: list = []


def test_video_depth_anything_streams_windows_and_equals_the_whole_sequence(tmp_path, read_spy, monkeypatch):
    import torch

    net = FakeVDA.install(monkeypatch)
    torch.manual_seed(0)
    weights = tmp_path / "video_depth_anything_vits.pth"
    torch.save(net(encoder="vits").state_dict(), weights)
    vda = {"weights": str(weights), "input_size": 28}
    frames, info, stored, stored_valid, _ = run_stage(tmp_path, 30, 3, "video_depth_anything", video_depth_anything=vda)
    assert max(read_spy) <= 3
    assert {s[:2] for s in FakeVDA.shapes} == {(1, 32)} and len(FakeVDA.shapes) == 2  # windows at 0 and 22
    # the whole clip at once through the same backend (its windowing is checked against the documented
    # algorithm in tests/backends): the stage's chunked reads and two-pass median change nothing
    whole = make_video_depth_backend("video_depth_anything", weights=str(weights), input_size=28)(frames)
    np.testing.assert_array_equal(stored_valid, whole.valid)
    np.testing.assert_array_equal(stored, normalised(whole.inv_depth, whole.valid))
    assert info["n_frames"] == 30 and "align_restarts" not in info  # the package aligns its own windows


def test_none_writes_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    ctx = UnitContext("toy", "seq", stage.Params(backend="none"), stage.Runtime(), out, {}, logging.getLogger("t"))
    assert stage.run_unit(ctx) == {"backend": "none", "n_frames": 0} and not list(out.iterdir())
