"""Video-depth pseudo-labels: window alignment, stereo labels, Depth Anything V2 loading, VDA errors."""

import numpy as np
import pytest

from endo3r.backends import WeightsNotFoundError
from endo3r.backends.video_depth import align_windows, fit_scale_shift, make_video_depth_backend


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
def tiny_depth_anything(tmp_path_factory):
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(0)
    backbone = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=56,
        out_indices=[1, 2, 3, 4],
        reshape_hidden_states=False,
    )
    cfg = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[8, 16, 16, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
    )
    model = DepthAnythingForDepthEstimation(cfg).eval()
    path = tmp_path_factory.mktemp("da") / "tiny-depth-anything"
    model.save_pretrained(path)
    return path, model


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
