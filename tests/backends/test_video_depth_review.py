"""Review fixes of the video-depth backends: metric / incomplete Depth Anything folders and metric Video Depth
Anything checkpoints are refused, and the window alignment restarts at a view change instead of inverting or
flattening the rest of the video (a steady clip is aligned exactly as before)."""

import json
import logging

import numpy as np
import pytest
from backend_scenes import amplify_depth_anything, reference_align

from endo3r.backends import WeightsNotFoundError
from endo3r.backends.video_depth import WindowAligner, fit_scale_shift, make_video_depth_backend


@pytest.fixture()
def tiny_folder(tmp_path, save_tiny_depth_anything):
    path = tmp_path / "tiny-depth-anything"
    save_tiny_depth_anything(path, image_size=56)
    return path


# ---------------------------------------------------------------- Depth Anything V2 folders


def test_metric_depth_anything_folder_is_refused(tiny_folder):
    # A Metric-*-hf folder differs from the relative one only in config.json (and its trained weights).
    cfg_file = tiny_folder / "config.json"
    cfg = json.loads(cfg_file.read_text())
    cfg.update(depth_estimation_type="metric", max_depth=20)
    cfg_file.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="metric depth model") as e:
        make_video_depth_backend("depth_anything_v2", model=str(tiny_folder), input_size=56, progress=False)
    assert str(tiny_folder) in str(e.value) and "Depth-Anything-V2-Small-hf" in str(e.value)


def _rewrite_weights(folder, edit):
    from safetensors.torch import load_file, save_file

    f = folder / "model.safetensors"
    tensors = load_file(str(f))
    save_file(edit(dict(tensors)), str(f), metadata={"format": "pt"})
    return tensors


def test_depth_anything_folder_with_missing_tensors_is_refused(tiny_folder):
    saved = _rewrite_weights(tiny_folder, lambda sd: {k: v for k, v in sd.items() if not k.startswith("head.")})
    dropped = sorted(k for k in saved if k.startswith("head."))
    with pytest.raises(WeightsNotFoundError) as e:
        make_video_depth_backend("depth_anything_v2", model=str(tiny_folder), input_size=56, progress=False)
    msg = str(e.value)
    assert str(tiny_folder) in msg and f"{len(dropped)} tensor(s)" in msg and f"first: {dropped[0]}" in msg


def test_depth_anything_folder_with_wrong_shaped_tensor_is_refused(tiny_folder):
    import torch

    def shrink(sd):
        sd["head.conv1.bias"] = torch.zeros(3)
        return sd

    _rewrite_weights(tiny_folder, shrink)
    with pytest.raises(WeightsNotFoundError, match=r"1 tensor\(s\) have the wrong shape.*head\.conv1\.bias") as e:
        make_video_depth_backend("depth_anything_v2", model=str(tiny_folder), input_size=56, progress=False)
    assert str(tiny_folder) in str(e.value)


def test_complete_folder_still_loads(tiny_folder):
    be = make_video_depth_backend("depth_anything_v2", model=str(tiny_folder), input_size=56, progress=False)
    assert be.model.config.depth_estimation_type == "relative"


# ---------------------------------------------------------------- Video Depth Anything checkpoints


@pytest.mark.parametrize("encoder", ["", "vits"])
def test_metric_video_depth_anything_checkpoint_is_refused(tmp_path, encoder):
    ckpt = tmp_path / "metric_video_depth_anything_vits.pth"
    ckpt.write_bytes(b"\0")
    with pytest.raises(ValueError, match="metric Video Depth Anything checkpoint") as e:
        make_video_depth_backend("video_depth_anything", weights=str(ckpt), encoder=encoder)
    assert str(ckpt) in str(e.value)


# ---------------------------------------------------------------- window alignment at a view change

H, W = 24, 32


def _slant():
    x = np.linspace(0, 1, W)[None].repeat(H, 0)
    return 0.02 + 0.03 * x  # tissue slanting away to the left: inverse depth rises to the right


def _network_like(truth, rng):
    """Per-frame predictions: each a positive affine map of the true inverse depth (what a relative model gives)."""
    return [(rng.uniform(0.5, 2.0) * t + rng.uniform(-0.005, 0.005)).astype(np.float32) for t in truth]


def test_cut_to_a_mirrored_view_keeps_near_and_far():
    # After the cut the same slant is seen the other way round: an unconstrained fit onto the old view has s < 0.
    inv_a = _slant()
    inv_b = inv_a[:, ::-1].copy()
    truth = [inv_a] * 6 + [inv_b] * 30
    rng = np.random.default_rng(0)
    aligner = WindowAligner(4)
    out = [aligner.push(p) for p in _network_like(truth, rng)]
    corr = [np.corrcoef(o.ravel(), t.ravel())[0, 1] for o, t in zip(out, truth)]
    np.testing.assert_allclose(corr, 1.0, atol=1e-6)
    assert aligner.restarts == 1 and aligner.frames == 36
    # The restart frame is rescaled onto the sequence's range (median of the frames before the cut), positively.
    assert np.median(out[6]) == pytest.approx(np.median(np.stack(out[3:6])), rel=1e-5)
    # After the restart the chain is exact again: frames 7.. carry frame 6's scale and shift of the truth.
    s, b = fit_scale_shift(inv_b, out[6])
    assert s > 0
    for o in out[7:]:
        np.testing.assert_allclose(o, s * inv_b + b, rtol=1e-4)


def test_cut_to_an_unrelated_view_keeps_its_contrast():
    # An unrelated view: the fitted scale is ~ 0 and the old chain flattened every later frame to a near constant.
    rng = np.random.default_rng(0)
    inv_c = 0.02 + 0.03 * (rng.standard_normal((H, W)).cumsum(0).cumsum(1) % 1.0)
    truth = [_slant()] * 6 + [inv_c] * 30
    aligner = WindowAligner(4)
    preds = _network_like(truth, rng)
    out = [aligner.push(p) for p in preds]
    for o in out[6:]:
        assert np.corrcoef(o.ravel(), inv_c.ravel())[0, 1] > 0.999
    # The restart is a positive rescale: the frame's contrast (std / mean) is its own; later frames keep it.
    contrast = [o.std() / o.mean() for o in out[6:]]
    assert contrast[0] == pytest.approx(preds[6].std() / preds[6].mean(), rel=1e-5)
    np.testing.assert_allclose(contrast, contrast[0], rtol=1e-4)
    assert aligner.restarts == 1


def test_a_steady_clip_is_aligned_as_the_window_definition_says():
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    truth = [
        1.0 / (40 + 0.3 * xx + 0.2 * yy + 5 * np.sin(xx / 5 + 0.1 * t) * np.cos(yy / 7) + 0.2 * t) for t in range(12)
    ]
    preds = np.stack(_network_like(truth, rng))
    valid = rng.random(preds.shape) > 0.2
    aligner = WindowAligner(4)
    got = np.stack([aligner.push(p, v) for p, v in zip(preds, valid)])
    # no restart on one steady view: the chain of least-squares fits solved independently (lstsq)
    np.testing.assert_allclose(got, reference_align(preds, valid, 4), rtol=1e-6)
    assert aligner.restarts == 0


def test_min_corr_is_validated():
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="min_corr"):
            WindowAligner(4, min_corr=bad)


def test_depth_anything_counts_and_logs_restarts(tiny_folder, caplog):
    be = make_video_depth_backend(
        "depth_anything_v2", model=str(tiny_folder), input_size=28, batch_size=2, align_window=3, progress=False
    )
    amplify_depth_anything(be)
    rng = np.random.default_rng(0)
    views = [rng.integers(0, 255, (H, W, 3)).astype(np.float64) for _ in range(2)]
    frames = np.stack([np.clip(views[t >= 3] + rng.normal(0, 5, (H, W, 3)), 0, 255) for t in range(6)]).astype(np.uint8)
    with caplog.at_level(logging.INFO, logger="endo3r.backends.video_depth"):
        lab = be(frames)
    assert be.align_restarts == 1
    assert sum("restarted 1 time(s) in 6 frames" in r.getMessage() for r in caplog.records) == 1
    raw = be.predict_frames(frames)
    for t in range(6):  # every label ranks pixels like the network's own prediction of that frame
        v = lab.valid[t]
        assert np.corrcoef(lab.inv_depth[t][v], raw[t][v])[0, 1] > 0.999
