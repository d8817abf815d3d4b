"""Video-depth pseudo-labels: window alignment, stereo labels, Depth Anything V2 loading, VDA errors, and the
streamed (bounded-memory) computations against whole-sequence references written from the documented formulas."""

import cv2
import numpy as np
import pytest
from backend_scenes import amplify_depth_anything, reference_align

from endo3r.backends import WeightsNotFoundError
from endo3r.backends.video_depth import (
    StreamingMedian,
    WindowAligner,
    align_windows,
    fit_scale_shift,
    make_video_depth_backend,
    stream_video_windows,
    vda_net_size,
)


def inv_depth_sequence(T=8, h=24, w=32, static=False):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    seq = []
    for t in range(T):
        s = 0 if static else t
        z = 40 + 0.3 * xx + 0.2 * yy + 5 * np.sin(xx / 5 + 0.1 * s) * np.cos(yy / 7) + 0.2 * s
        seq.append(1.0 / z)
    return np.stack(seq).astype(np.float32)


def test_fit_scale_shift_exact():
    rng = np.random.default_rng(0)
    x = rng.random((20, 30))
    s, b = fit_scale_shift(x, 2.5 * x - 0.7)
    assert s == pytest.approx(2.5) and b == pytest.approx(-0.7)
    assert fit_scale_shift(np.ones(5), np.ones(5)) == (1.0, 0.0)


@pytest.mark.parametrize("static", [True, False])
def test_align_windows_removes_per_frame_scale_shift(static):
    rng = np.random.default_rng(1)
    true = inv_depth_sequence(static=static)
    a = rng.uniform(0.5, 2.0, len(true))
    b = rng.uniform(-0.01, 0.01, len(true))
    a[0], b[0] = 1.0, 0.0  # frame 0 anchors the sequence's scale and shift
    preds = a[:, None, None] * true + b[:, None, None]
    aligned = align_windows(preds, window=4)
    err_raw = np.abs(preds - true).mean() / true.mean()
    err = np.abs(aligned - true).mean() / true.mean()
    err_max = np.abs(aligned - true).max() / true.mean()
    print(f"static={static}: relative error raw {err_raw:.3f}, aligned mean {err:.5f} max {err_max:.5f}")
    assert err_raw > 0.2
    # Exact for a static scene; with a moving scene the fit follows the change (drift stays small).
    assert err < (1e-5 if static else 2.5e-2) and err_max < (1e-4 if static else 5e-2)


def test_align_windows_validates():
    with pytest.raises(ValueError, match="window"):
        align_windows(np.zeros((3, 4, 4)), window=1)
    with pytest.raises(ValueError, match="T, H, W"):
        align_windows(np.zeros((4, 4)))


def test_stereo_label_is_inverse_depth():
    depth = np.array([[[50.0, 0.0], [25.0, 100.0]]], np.float32)
    lab = make_video_depth_backend("stereo")(depth)
    np.testing.assert_allclose(lab.inv_depth, [[[0.02, 0.0], [0.04, 0.01]]])
    np.testing.assert_array_equal(lab.valid, [[[True, False], [True, True]]])
    assert make_video_depth_backend("none") is None


@pytest.fixture(scope="module")
def tiny_depth_anything(tmp_path_factory, save_tiny_depth_anything):
    path = tmp_path_factory.mktemp("da") / "tiny-depth-anything"
    return path, save_tiny_depth_anything(path, image_size=56)


def test_depth_anything_loads_saved_model_and_labels_frames(tiny_depth_anything):
    import torch

    path, ref = tiny_depth_anything
    be = make_video_depth_backend("depth_anything_v2", model=str(path), input_size=56, batch_size=2)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 48, 64, 3), dtype=np.uint8)
    raw = be.predict_frames(frames)
    assert raw.shape == (3, 48, 64) and raw.dtype == np.float32
    # The network sees a multiple of 14 near input_size on the short side: 56 x 70 here.
    assert be._net_size(48, 64) == (56, 70)
    for k, v in ref.state_dict().items():
        assert torch.equal(v, be.model.state_dict()[k]), k
    lab = be(frames)
    assert lab.inv_depth.shape == (3, 48, 64) and lab.valid.dtype == bool
    assert np.all(lab.inv_depth[~lab.valid] == 0)


def test_depth_anything_missing_dir(tmp_path):
    with pytest.raises(WeightsNotFoundError, match="Depth-Anything-V2-Small-hf"):
        make_video_depth_backend("depth_anything_v2", model=str(tmp_path / "Depth-Anything-V2-Small-hf"))


def test_video_depth_anything_errors(tmp_path):
    with pytest.raises(WeightsNotFoundError, match="video_depth_anything_vits.pth"):
        make_video_depth_backend("video_depth_anything", weights=str(tmp_path / "video_depth_anything_vits.pth"))
    ckpt = tmp_path / "video_depth_anything_vits.pth"
    ckpt.write_bytes(b"\0")
    try:
        import video_depth_anything  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="Video-Depth-Anything"):
            make_video_depth_backend("video_depth_anything", weights=str(ckpt))


# ---------------------------------------------------------------- streaming: references from the formulas


def near_static_frames(rng, T, h=24, w=32, noise=20.0):
    """(T, h, w, 3) uint8: one random image plus per-frame noise, so a network's predictions of consecutive frames
    correlate like frames of one view (independent noise images would be a view change at every frame)."""
    base = rng.integers(0, 255, (h, w, 3)).astype(np.float64)
    return np.clip(base[None] + rng.normal(0, noise, (T, h, w, 3)), 0, 255).astype(np.uint8)


def test_window_aligner_streams_the_whole_sequence_alignment():
    rng = np.random.default_rng(3)
    true = inv_depth_sequence(T=11)
    preds = rng.uniform(0.5, 2.0, (11, 1, 1)) * true + rng.uniform(-0.01, 0.01, (11, 1, 1))
    valid = rng.random(preds.shape) > 0.2
    aligner = WindowAligner(4)
    streamed = np.stack([aligner.push(p, v) for p, v in zip(preds, valid)])
    np.testing.assert_allclose(streamed, reference_align(preds, valid, 4), rtol=1e-5)
    assert len(aligner._ref) == 3  # memory: window - 1 frames, whatever the length
    np.testing.assert_array_equal(align_windows(preds, valid, 4), streamed)


@pytest.mark.parametrize("n", [1, 2, 7, 1000, 1001])
def test_streaming_median_is_np_median_exactly(n):
    rng = np.random.default_rng(n)
    # mixed signs and magnitudes, many ties (a coarse grid), chunks of uneven sizes
    values = (rng.standard_normal(n) * 10.0 ** rng.integers(-6, 4, n)).astype(np.float32)
    values[: n // 3] = np.round(values[: n // 3], 1)
    cuts = np.sort(rng.integers(0, n, 4))
    med = StreamingMedian()
    for part in np.split(values, cuts):
        med.add(part)
    med.end_first_pass()
    for part in np.split(values, cuts[::-1].copy()[::-1]):
        med.add(part.reshape(-1, 1))
    assert med.value() == float(np.median(values))


def test_streaming_median_empty_and_misuse():
    med = StreamingMedian()
    with pytest.raises(RuntimeError, match="end_first_pass"):
        med.value()
    med.end_first_pass()
    assert med.value() is None
    med = StreamingMedian()
    med.add(np.ones(3, np.float32))
    med.end_first_pass()
    med.add(np.ones(2, np.float32))
    with pytest.raises(ValueError, match="3 and 2"):
        med.value()


def test_depth_anything_stream_matches_whole_sequence_in_bounded_batches(tiny_depth_anything):
    path, _ = tiny_depth_anything
    be = make_video_depth_backend("depth_anything_v2", model=str(path), input_size=28, batch_size=2, align_window=3)
    seen = []
    amplify_depth_anything(be, seen=seen)
    frames = near_static_frames(np.random.default_rng(0), 7)
    raw = be.predict_frames(frames)  # the unaligned network output of the whole clip
    seen.clear()
    chunks = list(be.stream(frames[i : i + 2] for i in range(0, 7, 2)))
    assert [len(c.valid) for c in chunks] == [2, 2, 2, 1]
    assert max(s[0] for s in seen) == 2  # the network never sees more than batch_size frames
    inv = np.concatenate([c.inv_depth for c in chunks])
    valid = np.concatenate([c.valid for c in chunks])
    v0 = np.isfinite(raw) & (raw > 0)
    ref = reference_align(raw, v0, 3)
    ref_valid = v0 & (ref > 0)
    assert be.align_restarts == 0  # one view throughout: the plain chain, which reference_align writes out
    np.testing.assert_array_equal(valid, ref_valid)
    np.testing.assert_allclose(inv, np.where(ref_valid, ref, 0), rtol=1e-4, atol=1e-6 * np.abs(ref).max())


def test_vda_net_size_follows_its_lower_bound_rule():
    # 256 x 320: the short side becomes 518; 320 * 518 / 256 = 647.5 -> 46.25 patches -> 46 * 14 = 644
    assert vda_net_size(256, 320, 518) == (518, 644)
    # wider than 16:9 (4:1): input 518 * 1.777 / 4 = 230.1 -> 230 -> 16 patches = 224; 400 * 2.24 = 896
    assert vda_net_size(100, 400, 518) == (224, 896)


INFER, OVERLAP, KEYS, INTERP = 32, 10, [0, 12, 24, 25, 26, 27, 28, 29, 30, 31], 8


def fake_vda_forward(x):
    """(1, T, 3, h, w) -> (1, T, h, w): each window gets its own scale and shift (as a video network's
    affine-invariant output would), so the alignment chain matters, plus a window-dependent non-affine part."""
    import torch

    base = x.mean(2) + 3.0
    s = 1.0 + 0.5 * torch.tanh(x.mean())
    # the window-dependent quadratic term makes windows differ by more than an affine map, so the blend shows
    return torch.relu(base * s + 0.3 * x[:, :, 0].mean() - 0.5 + 0.1 * torch.tanh(x.mean()) * base**2)


def reference_vda(frames, input_size):
    """Video Depth Anything's documented whole-video inference: pad with the last frame to whole windows, run
    every window (first 10 inputs = previous window's keyframes), then align window by window."""
    import torch
    import torch.nn.functional as F

    T, h, w = frames.shape[:3]
    nh, nw = vda_net_size(h, w, input_size)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    step = INFER - OVERLAP
    pad = (step - T % step) % step + OVERLAP
    video = list(frames) + [frames[-1]] * pad
    depths, prev = [], None
    for start in range(0, T, step):
        x = [cv2.resize(f.astype(np.float32) / 255.0, (nw, nh), interpolation=cv2.INTER_CUBIC) for f in video[start:]]
        x = torch.from_numpy(np.stack([((f - mean) / std).transpose(2, 0, 1) for f in x[:INFER]]).astype(np.float32))
        if prev is not None:
            x[:OVERLAP] = prev[KEYS]
        prev = x
        d = fake_vda_forward(x[None]).float()
        d = F.interpolate(d.flatten(0, 1)[:, None], size=(h, w), mode="bilinear", align_corners=True)[:, 0]
        depths.extend(d.numpy())
    out, ref = [], []
    for k in range(0, len(depths), INFER):
        win = depths[k : k + INFER]
        if not out:
            out, ref = list(win), [win[0], win[12]]
            continue
        p, t = np.concatenate(win[:2]), np.concatenate(ref)
        A = np.stack([p.ravel(), np.ones(p.size)], 1).astype(np.float64)
        (s, b), *_ = np.linalg.lstsq(A, t.ravel().astype(np.float64), rcond=None)
        post = [np.maximum(s * d + b, 0) for d in win[2:OVERLAP]]
        out[-INTERP:] = [
            a * (1 - i / (INTERP - 1)) + q * (i / (INTERP - 1)) for i, (a, q) in enumerate(zip(out[-INTERP:], post))
        ]
        out += [np.maximum(s * d + b, 0) for d in win[OVERLAP:]]
        ref = [ref[0], np.maximum(s * win[12] + b, 0)]
    return np.stack(out[:T])


@pytest.mark.parametrize("T,chunk", [(5, 2), (22, 22), (23, 3), (50, 7)])
def test_vda_windows_stream_matches_the_whole_video_inference(T, chunk):
    rng = np.random.default_rng(T)
    base = rng.integers(0, 255, (16, 20, 3)).astype(np.float32)
    frames = np.stack([np.clip(base * (0.6 + 0.4 * np.sin(0.3 * t)) + 10 * t % 40, 0, 255) for t in range(T)])
    frames = frames.astype(np.uint8)
    consumed, shapes, ahead = [0], [], []

    def chunks():
        for i in range(0, T, chunk):
            consumed[0] += len(frames[i : i + chunk])
            yield frames[i : i + chunk]

    def forward(x):
        shapes.append(tuple(x.shape))
        return fake_vda_forward(x)

    out, emitted = [], 0
    for part in stream_video_windows(forward, chunks(), input_size=28):
        emitted += len(part)
        ahead.append(consumed[0] - emitted)
        out.append(part)
    got = np.concatenate(out)
    assert got.shape == (T, 16, 20) and got.dtype == np.float32
    nh, nw = vda_net_size(16, 20, 28)
    assert set(shapes) == {(1, 32, 3, nh, nw)} and len(shapes) == -(-T // 22)
    # bounded: frames read but not yet labelled never exceed one window plus one chunk
    assert max(ahead) <= INFER + chunk
    ref = reference_vda(frames, 28)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())


def test_depth_anything_alignment_leaves_the_field_of_view_surround_out(tiny_depth_anything):
    path, _ = tiny_depth_anything
    be = make_video_depth_backend("depth_anything_v2", model=str(path), input_size=28, batch_size=2, align_window=3)
    amplify_depth_anything(be)
    frames = near_static_frames(np.random.default_rng(1), 5)
    area = np.zeros((24, 32), bool)
    area[4:20, 6:26] = True
    raw = be.predict_frames(frames)
    chunks = list(be.stream((frames[i : i + 2] for i in range(0, 5, 2)), area))
    valid = np.concatenate([c.valid for c in chunks])
    inv = np.concatenate([c.inv_depth for c in chunks])
    assert not valid[:, ~area].any()
    # the fit saw the inside only: the same as aligning with the surround marked invalid from the start
    v0 = np.isfinite(raw) & (raw > 0) & area[None]
    ref = reference_align(raw, v0, 3)
    ref_valid = v0 & (ref > 0)
    assert be.align_restarts == 0
    np.testing.assert_array_equal(valid, ref_valid)
    np.testing.assert_allclose(inv, np.where(ref_valid, ref, 0), rtol=1e-4, atol=1e-6 * np.abs(ref).max())
