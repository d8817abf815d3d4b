"""Edge branches of the preparation backends and stages: bad params and files give errors naming the key or file,
learned backends load random weights saved in their real format (also through the stages), empty / NaN / short
inputs give the analytic result."""

from __future__ import annotations

import io
import json
import logging
import tarfile

import cv2
import numpy as np
import pytest
import torch
from backend_scenes import ListSequence

from endo3r.backends.h5io import FramesH5, FramesH5Writer, write_frames_h5
from endo3r.backends.optical_flow import fb_consistency, make_flow_backend, warp_flow
from endo3r.backends.rectify import FinePairs, Rectifier, RectifyParams, crop_intrinsics, crop_resize, scale_intrinsics
from endo3r.backends.stereo_depth import (
    ReduceParams,
    disparity_to_depth,
    estimate_noise_dn,
    make_stereo_backend,
    reduce_depth,
)
from endo3r.backends.video_depth import (
    StreamingMedian,
    WindowAligner,
    _vda_fit,
    fit_scale_shift,
    make_video_depth_backend,
    stream_video_windows,
)
from endo3r.data.schema import DataError, Frame, OmniCamera, StereoCalibration
from pipeline import UnitContext, UpstreamUnit
from stages import optical_flow as flow_stage
from stages import pack as pack_stage
from stages import rectify as rectify_stage
from stages import stereo_depth as stereo_stage
from stages import video_depth as vd_stage

torch.set_num_threads(1)
LOG = logging.getLogger(__name__)
RNG = np.random.default_rng(0)
H, W = 16, 24
IMG = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)


def _seq(items, **kw) -> ListSequence:
    return ListSequence(dataset="toy", id="seq", root="/raw/toy/seq", items=items, **kw)


def _upstream(tmp_path, name: str, arrays: dict, attrs: dict | None = None) -> UpstreamUnit:
    folder = tmp_path / name / "seq"
    with FramesH5Writer(folder / f"{name}.h5", dtypes={"depth_stereo": "float32"}) as w:
        for k, v in arrays.items():
            w.append(k, v)
        w.attrs.update(attrs or {})
    return UpstreamUnit(dir=folder, files={f"{name}.h5": folder / f"{name}.h5"}, info={})


def _ctx(tmp_path, params, runtime, inputs) -> UnitContext:
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    return UnitContext("toy", "seq", params, runtime, out, inputs, LOG)


K_TOY = np.array([[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]])


# --- optical flow backends ---------------------------------------------------------------------------------------


def test_warp_flow_samples_at_p_plus_flow():
    gx = np.tile(np.arange(W, dtype=np.float32), (H, 1))[..., None]
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 1.5
    out = warp_flow(gx, flow)
    np.testing.assert_allclose(out[:, : W - 2, 0], gx[:, : W - 2, 0] + 1.5, atol=1e-4)
    assert np.all(out[:, -1, 0] == W - 1)  # border replicated


def test_flow_inputs_are_checked():
    be = make_flow_backend("dis", variational_iterations=2)
    assert be._dis.getVariationalRefinementIterations() == 2
    with pytest.raises(ValueError, match=r"img1 must be RGB uint8 \(H, W, 3\), got float32"):
        be(IMG, IMG.astype(np.float32))
    with pytest.raises(ValueError, match=r"img0 \(16, 24, 3\) and img1 \(16, 12, 3\) differ"):
        be.pair(IMG, IMG[:, :12].copy())
    with pytest.raises(ValueError, match="flows must both be"):
        fb_consistency(np.zeros((4, 4, 2)), np.zeros((4, 5, 2)))
    with pytest.raises(ValueError, match="dis.preset must be one of"):
        make_flow_backend("dis", preset="slow")
    with pytest.raises(ValueError, match="mask_erode_px must be >= 0"):
        make_flow_backend("dis", mask_erode_px=-1)


def test_fb_consistency_nan_flow_is_invalid():
    fwd = np.zeros((H, W, 2), np.float32)
    fwd[3, 4] = np.nan
    valid = fb_consistency(fwd, np.zeros_like(fwd))
    assert not valid[3, 4] and valid.sum() == H * W - 1


@pytest.fixture(scope="module")
def raft_small_state():
    from torchvision.models.optical_flow import raft_small

    torch.manual_seed(0)
    return raft_small(weights=None).state_dict()


def test_raft_weights_files_of_the_wrong_format(tmp_path, raft_small_state):
    text = tmp_path / "raft_small.pth"
    text.write_text("<html>404 Not Found</html>")
    with pytest.raises(ValueError, match=r"raft_small\.pth' is not a torch\.save file.*torchvision raft_small \.pth"):
        make_flow_backend("raft", model="raft_small", weights=str(text))
    tensor = tmp_path / "tensor.pth"
    torch.save(torch.zeros(3), tensor)
    with pytest.raises(ValueError, match=r"tensor\.pth' holds a Tensor, not a raft_small state_dict"):
        make_flow_backend("raft", model="raft_small", weights=str(tensor))
    # Same keys, one tensor of the wrong shape: torch's message (its last line) names the size mismatch.
    bad = dict(raft_small_state)
    key = next(k for k, v in bad.items() if v.ndim == 4)
    bad[key] = torch.zeros(1, 1, 1, 1)
    shaped = tmp_path / "shaped.pth"
    torch.save(bad, shaped)
    with pytest.raises(ValueError, match=r"shaped\.pth' is not a raft_small state_dict: .*size mismatch"):
        make_flow_backend("raft", model="raft_small", weights=str(shaped))
    with pytest.raises(ValueError, match="raft.model must be raft_large or raft_small, got 'raft_tiny'"):
        make_flow_backend("raft", model="raft_tiny", weights=str(shaped))
    with pytest.raises(ValueError, match="num_flow_updates must be in 1..64, got 0"):
        make_flow_backend("raft", model="raft_small", weights=str(shaped), num_flow_updates=0)


def test_raft_checkpoint_with_a_state_dict_entry_loads_through_the_stage(tmp_path, raft_small_state):
    path = tmp_path / "ckpt.pth"
    torch.save({"state_dict": raft_small_state, "epoch": 3}, path)
    params = flow_stage.Params(backend="raft", raft=flow_stage.RaftParams(model="raft_small", weights=str(path)))
    be = flow_stage.build_backend(params, flow_stage.Runtime(batch_size=3))
    assert be.weights_path == path and be.params.batch_size == 3 and be.params.num_flow_updates == 12
    for k, v in raft_small_state.items():
        assert torch.equal(be.model.state_dict()[k], v), k
    assert flow_stage.hashed_files(params) == [path]
    with pytest.raises(ValueError, match="stages.optical_flow.params.backend must be 'dis' or 'raft', got 'lk'"):
        flow_stage.build_backend(flow_stage.Params(backend="lk"), flow_stage.Runtime())


# --- stereo backends ---------------------------------------------------------------------------------------------


def test_noise_estimate_of_a_colour_image():
    noise = np.random.default_rng(1).normal(0, 4.0, (96, 96))
    img = np.clip(128 + noise, 0, 255)[..., None].repeat(3, axis=2)
    assert estimate_noise_dn(img) == pytest.approx(4.0, rel=0.05)
    with pytest.raises(ValueError, match=r"at least 3x3 pixels, got shape \(2, 5\)"):
        estimate_noise_dn(np.zeros((2, 5)))


def test_disparity_to_depth_is_f_b_over_d_with_nan_and_range_checks():
    disp = np.array([[10.0, np.nan, 0.0, 0.5]], np.float32)
    res = disparity_to_depth(disp, 100.0, 5.0, np.ones(disp.shape, bool), 1.0, 300.0)
    np.testing.assert_array_equal(res.depth_mm, [[50.0, 0, 0, 0]])  # 0.5 px -> 1000 mm, beyond the range
    np.testing.assert_array_equal(res.valid, [[True, False, False, False]])
    with pytest.raises(ValueError, match="focal_px and baseline_mm must be > 0, got 0.0, 5.0"):
        disparity_to_depth(disp, 0.0, 5.0, res.valid, 1.0, 300.0)


def test_sgbm_params_are_checked_at_construction():
    for kw, msg in [
        ({"block_size": 4}, "block_size must be odd in 1..11, got 4"),
        ({"mode": "bm"}, "sgbm.mode must be one of"),
        ({"median_ksize": 7}, "median_ksize must be 0, 1 \\(off\\), 3 or 5, got 7"),
        ({"median_ksize": 4}, "median_ksize must be 0, 1 \\(off\\), 3 or 5, got 4"),
        ({"clahe_tile": 0}, "clahe_tile must be >= 1 when clahe_clip > 0, got 0"),
    ]:
        with pytest.raises(ValueError, match=msg):
            make_stereo_backend("sgbm", **kw)
    make_stereo_backend("sgbm", clahe_clip=0.0, clahe_tile=0)  # CLAHE off: the tile count is unused


def _shifted_pair(h=48, w=96, d=6, seed=2):
    tex = np.random.default_rng(seed).integers(0, 256, (h, w + d, 3), dtype=np.uint8)
    tex = cv2.GaussianBlur(tex, (0, 0), 0.8)
    return np.ascontiguousarray(tex[:, :w]), np.ascontiguousarray(tex[:, d:])  # right[x - d] = left[x]


def test_sgbm_on_rgb_finds_the_known_disparity_and_checks_images():
    left, right = _shifted_pair()
    be = make_stereo_backend("sgbm", grayscale=False, num_disparities=16, block_size=5, lr_right_scale=1)
    res = be(left, right, focal_px=60.0, baseline_mm=4.0)
    err = np.abs(res.disparity[res.valid] - 6.0)
    assert res.valid.mean() > 0.85 and np.median(err) <= 1 / 16 and (err <= 0.25).mean() > 0.95 and err.max() < 1.5
    assert np.median(res.depth_mm[res.valid]) == pytest.approx(40.0, abs=0.5)  # f * B / d = 60 * 4 / 6
    with pytest.raises(ValueError, match="images must be RGB uint8"):
        be(left.astype(np.float32), right, 60.0, 4.0)
    with pytest.raises(ValueError, match=r"left \(48, 96, 3\) and right \(48, 80, 3\) differ"):
        be.disparity(left, np.ascontiguousarray(right[:, :80]))


class TupleStereo(torch.nn.Module):
    """Coarse and fine disparity; the fine one (last) is a constant 5 px."""

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fine = torch.full_like(left[:, :1], 5.0) + 0.0 * right[:, :1]
        return fine * 0.5, fine


class CroppedStereo(torch.nn.Module):
    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return left[:, 0, :-1, :] + right[:, 0, :-1, :]


@pytest.fixture(scope="module")
def tuple_stereo_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("ts") / "tuple_stereo.pt"
    torch.jit.save(torch.jit.script(TupleStereo()), str(path))
    return path


def test_torchscript_stereo_tuple_output_bad_shapes_and_params(tmp_path, tuple_stereo_file):
    be = make_stereo_backend("torchscript", weights=str(tuple_stereo_file), pad_multiple=8)
    res = be(IMG, IMG, focal_px=30.0, baseline_mm=2.0)
    np.testing.assert_array_equal(res.disparity, np.full((H, W), 5.0, np.float32))
    np.testing.assert_allclose(res.depth_mm, 12.0)
    with pytest.raises(ValueError, match=r"uint8 \(16, 24, 3\) and float32 \(16, 24, 3\)"):
        be.disparity(IMG, IMG.astype(np.float32))
    with pytest.raises(ValueError, match="torchscript.pad_multiple must be >= 1, got 0"):
        make_stereo_backend("torchscript", weights=str(tuple_stereo_file), pad_multiple=0)
    cropped = tmp_path / "cropped.pt"
    torch.jit.save(torch.jit.script(CroppedStereo()), str(cropped))
    with pytest.raises(ValueError, match=r"model returned shape \(31, 32\), expected disparity of the padded input"):
        make_stereo_backend("torchscript", weights=str(cropped)).disparity(IMG, IMG)


def test_reduce_depth_bad_arguments_and_nan():
    with pytest.raises(ValueError, match="scale must be an integer >= 1, got 1.5"):
        reduce_depth(np.ones((4, 4)), np.ones((4, 4), bool), 1.5)
    with pytest.raises(ValueError, match=r"min_valid_fraction must be in \(0, 1\]"):
        reduce_depth(np.ones((4, 4)), np.ones((4, 4), bool), 2, ReduceParams(min_valid_fraction=0.0))
    with pytest.raises(ValueError, match=r"same \(H, W\), got \(4, 4\), \(4, 2\)"):
        reduce_depth(np.ones((4, 4)), np.ones((4, 2), bool), 2)
    depth = np.full((4, 4), 10.0, np.float32)
    depth[:2, :2] = np.nan  # one working pixel's whole block is NaN
    out, valid = reduce_depth(depth, np.ones((4, 4), bool), 2)
    np.testing.assert_array_equal(valid, [[False, True], [True, True]])
    np.testing.assert_array_equal(out, [[0, 10], [10, 10]])


# --- video depth backends ----------------------------------------------------------------------------------------


def test_fit_scale_shift_and_window_aligner_edges():
    x = np.linspace(1, 2, 20)
    assert fit_scale_shift(x, 2 * x + 3) == pytest.approx((2.0, 3.0))
    assert fit_scale_shift(np.array([1.0, np.nan]), np.array([2.0, 3.0])) == (1.0, 0.0)  # one finite sample
    assert fit_scale_shift(np.ones(5), np.arange(5.0)) == (1.0, 0.0)  # no spread: not identifiable
    with pytest.raises(ValueError, match=r"pred must be \(H, W\), got \(1, 2, 2\)"):
        WindowAligner(3).push(np.zeros((1, 2, 2)))
    med = StreamingMedian()
    med.end_first_pass()
    assert med.value() is None
    with pytest.raises(RuntimeError, match="end_first_pass called twice"):
        med.end_first_pass()
    assert _vda_fit(np.zeros(6), np.ones(6)) == (1.0, 0.0)  # singular normal equations


def test_vda_windows_of_a_constant_network_and_bad_streams():
    def forward(x):  # (1, 32, 3, nh, nw) -> (1, 32, nh, nw): the same inverse depth for every frame
        return torch.full((1, x.shape[1], *x.shape[-2:]), 2.0)

    frames = np.random.default_rng(3).integers(0, 256, (27, 10, 14, 3), dtype=np.uint8)
    chunks = [frames[:5], frames[5:]]
    out = np.concatenate(list(stream_video_windows(forward, chunks, input_size=14)))
    np.testing.assert_array_equal(out, np.full((27, 10, 14), 2.0, np.float32))
    assert list(stream_video_windows(forward, [], input_size=14)) == []
    with pytest.raises(ValueError, match=r"frame 3 is \(9, 14\), the video's frames are \(10, 14\)"):
        list(stream_video_windows(forward, [frames[:3], frames[3:5, :9]], input_size=14))
    with pytest.raises(ValueError, match=r"frames must be \(T, H, W, 3\) uint8 RGB, got float32"):
        list(stream_video_windows(forward, [frames.astype(np.float32)], input_size=14))
    with pytest.raises(ValueError, match="video_depth.backend must be one of"):
        make_video_depth_backend("midas")


def test_depth_anything_dir_without_config_and_empty_input(tmp_path, save_tiny_depth_anything):
    empty = tmp_path / "Depth-Anything-V2-Small-hf"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="Depth-Anything-V2-Small-hf' has no config.json"):
        make_video_depth_backend("depth_anything_v2", model=str(empty))
    model_dir = tmp_path / "tiny"
    save_tiny_depth_anything(model_dir, image_size=28)
    be = make_video_depth_backend("depth_anything_v2", model=str(model_dir), input_size=28)
    with pytest.raises(ValueError, match="no frames given"):
        be(np.zeros((0, 28, 28, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\) uint8 RGB, got uint8 \(28, 28, 3\)"):
        be(np.zeros((28, 28, 3), np.uint8))


# --- h5io -----------------------------------------------------------------------------------------------------------


def test_h5_writer_bad_options_names_and_use(tmp_path):
    with pytest.raises(ValueError, match="compression must be 'gzip' or 'lzf', got 'zstd'"):
        FramesH5Writer(tmp_path / "a.h5", compression="zstd")
    with pytest.raises(ValueError, match="float_dtype must be float16, float32 or float64, got 'float8'"):
        FramesH5Writer(tmp_path / "a.h5", float_dtype="float8")
    for q in (0.0, -0.5, float("nan")):
        with pytest.raises(ValueError, match=r"quantum\['flow'\] must be a finite step > 0"):
            write_frames_h5(tmp_path / "a.h5", {"flow": np.ones((1, 2))}, quantum={"flow": q})
    with pytest.raises(RuntimeError, match="use it as a context manager"):
        FramesH5Writer(tmp_path / "a.h5").append("x", np.zeros((1, 2)))
    with pytest.raises(ValueError, match="'a/b' must be a \\(T, ...\\) array with a name without '/'"):
        write_frames_h5(tmp_path / "a.h5", {"a/b": np.zeros((1, 2))})
    assert not (tmp_path / "a.h5").exists() and list(tmp_path.iterdir()) == []  # no temporary left behind


def test_h5_empty_frames_append_twice_and_reader_context(tmp_path):
    path = tmp_path / "e.h5"
    with FramesH5Writer(path) as w:
        w.append("keypoints", np.zeros((2, 0, 2), np.float32))
        w.append("keypoints", np.zeros((3, 0, 2), np.float32))
        w.append("depth", np.full((2, 2, 2), 1.5, np.float32))
    with FramesH5(path) as r:
        assert r.read("keypoints").shape == (5, 0, 2) and r.length("keypoints") == 5
        np.testing.assert_array_equal(r.read("depth", 1), np.full((2, 2), 1.5, np.float32))
    assert r._file is None  # closed on exit, reopened on the next read
    assert r.read("depth").dtype == np.float32


# --- rectify backend ---------------------------------------------------------------------------------------------


def test_rectifier_bad_inputs():
    with pytest.raises(ValueError, match=r"K must be \(3, 3\), got \(2, 3\)"):
        scale_intrinsics(np.zeros((2, 3)), (4, 4), (2, 2))
    with pytest.raises(ValueError, match="width and height must be >= 1 px, got 0x16"):
        Rectifier.already_rectified(K_TOY, 4.0, (W, H), RectifyParams(width=0, height=16))
    cal = StereoCalibration(K_TOY, np.zeros(5), K_TOY, np.zeros(5), np.eye(3), np.array([-4.0, 0, 0]), (W, H))
    with pytest.raises(ValueError, match="width and height must be >= 1 px, got 24x0"):
        Rectifier(cal, RectifyParams(width=W, height=0))
    rect = Rectifier(cal, RectifyParams(width=W, height=H))
    with pytest.raises(ValueError, match="side must be 'left' or 'right', got 'middle'"):
        rect.rectify_image(IMG, "middle")
    with pytest.raises(ValueError, match="right must be uint8"):
        rect.rectify_image(IMG.astype(np.float32), "right")
    with pytest.raises(ValueError, match=r"depth must be \(H, W\), got \(1, 16, 24\)"):
        rect.rectify_depth(np.ones((1, H, W)))


@pytest.mark.parametrize("shape", [(8, 4), (4, 8)])
def test_crop_resize_crops_the_centre_like_crop_intrinsics(shape):
    h, w = shape
    arr = np.arange(h * w, dtype=np.float32).reshape(h, w)
    out = crop_resize(arr, (2, 2), cv2.INTER_AREA)
    crop = arr[2:6] if h > w else arr[:, 2:6]  # the centred 4x4
    np.testing.assert_allclose(out, crop.reshape(2, 2, 2, 2).mean(axis=(1, 3)))
    K = np.array([[10.0, 0, (w - 1) / 2], [0, 10.0, (h - 1) / 2], [0, 0, 1]])
    # The centre stays the centre, and the focal halves with the 4 -> 2 resize.
    np.testing.assert_allclose(crop_intrinsics(K, (w, h), (2, 2)), [[5, 0, 0.5], [0, 5, 0.5], [0, 0, 1]])


def test_fine_pairs_resize_and_errors():
    fine_img = np.kron(IMG, np.ones((2, 2, 1), np.uint8))  # (32, 48): every 2x2 block one colour
    raw = np.kron(fine_img, np.ones((2, 2, 1), np.uint8))  # (64, 96) raw, already rectified
    first = Frame(0, raw, image_right=raw[:, ::-1].copy(), K=scale_intrinsics(K_TOY, (W, H), (4 * W, 4 * H)))
    seq = _seq([first], rectified=True, baseline_mm=4.0)
    fp = FinePairs(seq, first, K_TOY, None, (W, H), 2)
    left, right = fp.pair(first)
    np.testing.assert_array_equal(left, fine_img)  # area resize of constant 2x2 blocks is exact
    np.testing.assert_array_equal(right, fine_img[:, ::-1])
    with pytest.raises(DataError, match="frame 4: stereo frame has no right image"):
        fp.pair(Frame(4, raw))
    with pytest.raises(DataError, match=r"frame 5: right image is \(48, 32\), expected \(96, 64\)"):
        fp.pair(Frame(5, raw, image_right=fine_img))
    with pytest.raises(DataError, match=r"has no baseline_mm \(stereo depth is f \* B / d\)"):
        FinePairs(_seq([first], rectified=True), first, K_TOY, None, (W, H), 2)
    with pytest.raises(ValueError, match="this one is monocular"):
        FinePairs(_seq([Frame(0, raw)]), Frame(0, raw), K_TOY, None, (W, H), 2)
    cal = StereoCalibration(K_TOY, np.zeros(5), K_TOY, np.zeros(5), np.eye(3), np.array([-4.0, 0, 0]), (W, H))
    turned = cv2.Rodrigues(np.array([0.0, 0.1, 0.0]))[0]
    with pytest.raises(ValueError, match="rectify's R1 differs from the calibration's; rerun rectify"):
        FinePairs(_seq([Frame(0, IMG, IMG)], stereo=cal), Frame(0, IMG, IMG), K_TOY, turned, (W, H), 2)


# --- stages --------------------------------------------------------------------------------------------------------


def test_rectify_stage_omni_pinhole_model_passes_images_through(tmp_path):
    # An omni model with only a0 is a pinhole of focal a0: undistorting to that pinhole is the identity.
    omni = OmniCamera(width=W, height=H, cx=K_TOY[0, 2], cy=K_TOY[1, 2], a0=20.0)
    depth = np.full((H, W), 30.0, np.float32)
    frames = [Frame(i, np.roll(IMG, i, axis=1), K=K_TOY, depth_gt=depth) for i in range(2)]
    p = rectify_stage.Params(width=W, height=H, fov=False)
    info = rectify_stage.run_unit(_ctx(tmp_path, p, None, {"raw": _seq(frames, omni=omni)}))
    assert info["n_frames"] == 2 and info["kind"] == "mono" and info["has_depth_gt"]
    r = FramesH5(tmp_path / "out" / "rectify.h5")
    assert r.attrs["omni"]
    np.testing.assert_allclose(r.attrs["K"], K_TOY)
    inner = (slice(1, -1), slice(1, -1))  # border pixels sample at x = W-1 +- float error: may count as outside
    np.testing.assert_array_equal(r.read("left", 1)[inner], frames[1].image[inner])
    np.testing.assert_array_equal(r.read("depth_gt", 0)[inner], 30.0)
    assert r.read("valid_area", 0)[inner].all()


def test_rectify_stage_bad_sequences(tmp_path):
    p = rectify_stage.Params(width=W, height=H, fov=False)

    def run(seq, params=p):
        out = tmp_path / f"o{len(list(tmp_path.iterdir()))}"
        out.mkdir()
        return rectify_stage.run_unit(UnitContext("toy", "seq", params, None, out, {"raw": seq}, LOG))

    with pytest.raises(DataError, match="sequence 'seq' has no frames"):
        run(_seq([]))
    with pytest.raises(
        DataError, match=r"rectified stereo sequence 'seq' has no K \(.*source\.options\.baseline_mm=<mm>"
    ):
        run(_seq([Frame(0, IMG, IMG)], rectified=True, baseline_mm=4.0))
    omni = OmniCamera(width=W, height=H, cx=11.5, cy=7.5, a0=20.0)
    with pytest.raises(DataError, match="has an omnidirectional model but no pinhole K"):
        run(_seq([Frame(0, IMG)], omni=omni))
    with pytest.raises(DataError, match=r"frame 1: image is \(12, 16\), the omni model is for \(24, 16\)"):
        run(_seq([Frame(0, IMG, K=K_TOY), Frame(1, IMG[:, :12].copy(), K=K_TOY)], omni=omni))
    cal = StereoCalibration(K_TOY, np.zeros(5), K_TOY, np.zeros(5), np.eye(3), np.array([-4.0, 0, 0]), (W, H))
    with pytest.raises(DataError, match="frame 1: stereo sequence frame has no right image"):
        run(_seq([Frame(0, IMG, IMG), Frame(1, IMG)], stereo=cal))
    depth = np.ones((H, W), np.float32)
    with pytest.raises(DataError, match="depth_gt is given for 1 of 2 frames of 'seq'"):
        run(_seq([Frame(0, IMG, depth_gt=depth), Frame(1, IMG)]))
    with pytest.raises(ValueError, match="stages.rectify.params.width and height must be integers >= 1, got 0x16"):
        run(_seq([Frame(0, IMG)]), rectify_stage.Params(width=0, height=H))


def test_optical_flow_stage_short_sequence_and_bad_params(tmp_path):
    rect = _upstream(tmp_path, "rectify", {"left": np.stack([IMG, IMG]), "valid_area": np.ones((1, H, W), bool)})
    p = flow_stage.Params(strides=[1, 3])
    info = flow_stage.run_unit(_ctx(tmp_path, p, flow_stage.Runtime(threads=1), {"rectify": rect}))
    assert info["strides"] == [1, 3] and info["valid_fraction"] > 0.9  # identical frames: zero flow, valid
    r = FramesH5(tmp_path / "out" / "optical_flow.h5")
    assert r.read("flow_fwd_s3").shape == (0, H, W, 2) and r.read("valid_bwd_s3").shape == (0, H, W)
    assert r.read("valid_fwd_s3").dtype == bool and r.length("flow_fwd") == 1
    with pytest.raises(ValueError, match=r"strides must be positive integers, got \[1, 0\]"):
        flow_stage.run_unit(_ctx(tmp_path, flow_stage.Params(strides=[1, 0]), flow_stage.Runtime(), {"rectify": rect}))
    odd = _upstream(tmp_path / "odd", "rectify", {"left": IMG[None], "valid_area": np.ones((1, 4, 4), bool)})
    with pytest.raises(ValueError, match=r"toy/seq: rectify valid_area is \(4, 4\), frames are \(16, 24\)"):
        flow_stage.run_unit(_ctx(tmp_path, flow_stage.Params(), flow_stage.Runtime(threads=1), {"rectify": odd}))


def test_stereo_stage_runs_a_learned_network_file(tmp_path, tuple_stereo_file):
    arrays = {"left": IMG[None], "right": IMG[None], "valid_area": np.ones((1, H, W), bool)}
    rect = _upstream(tmp_path, "rectify", arrays, {"K": K_TOY, "baseline_mm": 3.0})
    p = stereo_stage.Params(backend="torchscript", torchscript=stereo_stage.TorchScriptParams(str(tuple_stereo_file)))
    assert stereo_stage.hashed_files(p) == [tuple_stereo_file]
    info = stereo_stage.run_unit(_ctx(tmp_path, p, stereo_stage.Runtime(), {"rectify": rect, "raw": None}))
    assert info == {"n_frames": 1, "valid_fraction": 1.0}
    # 5 px disparity, f = 20 px, B = 3 mm: 12 mm everywhere (exact in float16).
    np.testing.assert_array_equal(FramesH5(tmp_path / "out" / "stereo_depth.h5").read("depth_stereo", 0), 12.0)
    with pytest.raises(ValueError, match="stages.stereo_depth.params.backend must be 'sgbm' or 'torchscript'"):
        stereo_stage.build_backend(stereo_stage.Params(backend="psm"), stereo_stage.Runtime())


def test_stereo_stage_refuses_mono_empty_raw_and_missing_k(tmp_path):
    mono = _upstream(tmp_path / "m", "rectify", {"left": IMG[None]})
    with pytest.raises(ValueError, match="toy/seq: stereo_depth needs a stereo dataset, rectify has no right view"):
        stereo_stage.run_unit(_ctx(tmp_path, stereo_stage.Params(), stereo_stage.Runtime(), {"rectify": mono}))
    no_k = _upstream(tmp_path / "k", "rectify", {"left": IMG[None], "right": IMG[None]}, {"baseline_mm": 3.0})
    p = stereo_stage.Params(scale=2)
    with pytest.raises(DataError, match="sequence 'seq' has no frames"):
        stereo_stage.run_unit(_ctx(tmp_path, p, stereo_stage.Runtime(), {"rectify": no_k, "raw": _seq([])}))
    raw = _seq([Frame(0, IMG, IMG)], rectified=True, baseline_mm=3.0)
    with pytest.raises(ValueError, match="toy/seq: rectify stored no K; stereo_depth needs the rectified K"):
        stereo_stage.run_unit(_ctx(tmp_path, p, stereo_stage.Runtime(), {"rectify": no_k, "raw": raw}))


def test_video_depth_stage_params_files_and_inputs(tmp_path):
    folder = tmp_path / "da"
    folder.mkdir()
    for name in ("model.safetensors", "config.json", ".DS_Store"):
        (folder / name).write_text("x")
    p = vd_stage.Params(backend="depth_anything_v2")
    p.depth_anything_v2.model = str(folder)
    assert vd_stage.hashed_files(p) == [folder / "config.json", folder / "model.safetensors"]
    p.depth_anything_v2.model = str(tmp_path / "missing")
    want = r"\(stages.video_depth.params.depth_anything_v2.model\): directory '.*missing' does not exist. It comes from"
    with pytest.raises(FileNotFoundError, match=want):
        vd_stage.hashed_files(p)
    vda = vd_stage.Params(backend="video_depth_anything")
    (tmp_path / "video_depth_anything_vits.pth").write_bytes(b"x")
    vda.video_depth_anything.weights = str(tmp_path / "video_depth_anything_vits.pth")
    assert vd_stage.hashed_files(vda) == [tmp_path / "video_depth_anything_vits.pth"]
    area = np.ones((1, H, W), bool)
    area[0, 0, 0] = False
    rect = _upstream(tmp_path, "rectify", {"left": IMG[None], "valid_area": area})
    with pytest.raises(ValueError, match="backend must be one of .*got 'midas'"):
        vd_stage.run_unit(_ctx(tmp_path, vd_stage.Params(backend="midas"), vd_stage.Runtime(), {"rectify": rect}))
    with pytest.raises(ValueError, match="toy: video_depth backend 'stereo' needs the stereo_depth stage"):
        vd_stage.run_unit(_ctx(tmp_path, vd_stage.Params(backend="stereo"), vd_stage.Runtime(), {"rectify": rect}))
    small = _upstream(tmp_path, "stereo_depth", {"depth_stereo": np.ones((1, 4, 4)), "valid": np.ones((1, 4, 4), bool)})
    inputs = {"rectify": rect, "stereo_depth": small}
    with pytest.raises(ValueError, match=r"labels are \(4, 4\), rectify valid_area is \(16, 24\)"):
        vd_stage.run_unit(_ctx(tmp_path, vd_stage.Params(backend="stereo"), vd_stage.Runtime(), inputs))
    assert not (tmp_path / "out" / ".video_depth.float32.h5").exists()


def _pack_inputs(tmp_path, T=3, stereo=True, gt=False):
    area = np.ones((1, H, W), bool)
    area[0, :, :2] = False
    arrays = {"left": np.stack([IMG] * T), "valid_area": area}
    if gt:
        arrays["depth_gt"] = np.full((T, H, W), 17.0, np.float32)
    rect = _upstream(tmp_path, "rectify", arrays, {"K": K_TOY})
    flows = {n: np.zeros((T - 1, H, W, 2), np.float32) for n in ("flow_fwd", "flow_bwd")}
    flows.update({n: np.ones((T - 1, H, W), bool) for n in ("valid_fwd", "valid_bwd")})
    vd = UpstreamUnit(dir=tmp_path, files={}, info={"backend": "none"})
    inputs = {"rectify": rect, "optical_flow": _upstream(tmp_path, "optical_flow", flows), "video_depth": vd}
    if stereo:
        depth = np.full((T, H, W), 42.0, np.float32)
        inputs["stereo_depth"] = _upstream(tmp_path, "stereo_depth", {"depth_stereo": depth})
    return inputs


def _samples(tar_path):
    out = {}
    with tarfile.open(tar_path) as tf:
        for m in tf.getmembers():
            out[m.name.split(".", 1)[1]] = tf.extractfile(m).read()
    return out


def test_pack_depth_sources_and_bad_params(tmp_path):
    p = pack_stage.Params(clip_len=3, supervision=pack_stage.Supervision(metric=True))
    info = pack_stage.run_unit(_ctx(tmp_path, p, None, _pack_inputs(tmp_path)))
    assert info["depth_source"] == "stereo" and info["samples"] == 1
    assert info["supervision"] == {"conf": False, "flow": True, "depth": False, "metric": True}  # no T_wc, no pseudo
    s = _samples(tmp_path / "out" / "seq-000000.tar")
    depth = np.load(io.BytesIO(s["depth.npy"]))
    assert depth.dtype == np.float16 and np.all(depth[:, :, 2:] == 42.0) and np.all(depth[:, :, :2] == 0)
    assert json.loads(s["meta.json"])["depth_source"] == "stereo" and "t_wc.npy" not in s

    none_dir = tmp_path / "none"
    none_dir.mkdir()
    info = pack_stage.run_unit(_ctx(none_dir, p, None, _pack_inputs(none_dir, stereo=False)))
    assert info["depth_source"] == "none" and not info["supervision"]["metric"]
    assert "depth.npy" not in _samples(none_dir / "out" / "seq-000000.tar")

    with pytest.raises(ValueError, match="pack.stride=2 needs optical_flow.strides to contain 2 .*'flow_fwd'"):
        pack_stage.run_unit(_ctx(tmp_path, pack_stage.Params(stride=2), None, _pack_inputs(tmp_path / "s2")))
    with pytest.raises(ValueError, match=r"clip_len must be >= 2.*\(got 1, 1, 0, 64\)"):
        pack_stage.clip_starts(10, pack_stage.Params(clip_len=1))


def test_pack_depth_source_picks_gt_or_stereo_and_refuses_a_source_the_dataset_lacks(tmp_path):
    def packed_depth(folder, **params):
        folder.mkdir()
        inputs = _pack_inputs(folder, stereo=params.pop("stereo", True), gt=params.pop("gt", True))
        info = pack_stage.run_unit(_ctx(folder, pack_stage.Params(clip_len=3, **params), None, inputs))
        s = _samples(folder / "out" / "seq-000000.tar")
        return info["depth_source"], json.loads(s["meta.json"])["depth_source"], np.load(io.BytesIO(s["depth.npy"]))

    # auto: the dataset's GT wins over stereo (17 mm vs 42 mm); "stereo" follows the paper for a stereo dataset
    source, meta, depth = packed_depth(tmp_path / "auto")
    assert source == meta == "gt" and np.all(depth[:, :, 2:] == 17.0) and np.all(depth[:, :, :2] == 0)
    source, meta, depth = packed_depth(tmp_path / "stereo", depth_source="stereo")
    assert source == meta == "stereo" and np.all(depth[:, :, 2:] == 42.0)
    source, _, depth = packed_depth(tmp_path / "gt", depth_source="gt", stereo=False)
    assert source == "gt" and np.all(depth[:, :, 2:] == 17.0)

    key = "stages.pack.params.depth_source"
    with pytest.raises(ValueError, match=rf"toy/seq: {key}=gt but rectify stored no GT depth"):
        packed_depth(tmp_path / "no_gt", depth_source="gt", gt=False)
    with pytest.raises(ValueError, match=rf"toy/seq: {key}=stereo but the dataset's stages list has no stereo_depth"):
        packed_depth(tmp_path / "no_stereo", depth_source="stereo", stereo=False)
    with pytest.raises(ValueError, match=rf"{key} must be one of \('auto', 'gt', 'stereo'\), got 'lidar'"):
        packed_depth(tmp_path / "bad", depth_source="lidar")
