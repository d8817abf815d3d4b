"""The endoscope's field of view in the online loop: pixels of the black surround never reach K, T_wc or outputs.

The network is replaced by a stub that returns a synthetic clip's ground-truth pointmap inside a circular view
that widens over the clip, and random points outside it; the frames are painted black outside the circle.
"""

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from _gt_model import GroundTruthModel as _GroundTruthModel

from endo3r.backends.fov import detect_fov
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.export.writer import save_results
from endo3r.geometry.camera import UNRECORDED_PRINCIPAL_POINT
from endo3r.model import Endo3R, ModelConfig
from endo3r.model.cameras import depth_from_global, intrinsics_from_pointmap, pose_from_pointmap
from endo3r.model.memory import AppendAllMemory
from endo3r.options import ReconstructorOptions, build_reconstructor
from endo3r.reconstruct import Reconstructor, main

H, W = 64, 80
CONF_INSIDE = 3.0


def GroundTruthModel(pts_world: np.ndarray) -> _GroundTruthModel:
    return _GroundTruthModel(pts_world, conf=CONF_INSIDE)


@pytest.fixture(scope="module")
def scene():
    """GT geometry (a centred K: the Reconstructor puts the principal point at the image centre), painted frames."""
    clip = generate(SyntheticConfig(num_frames=6, width=W, height=H, rig="rectified", deformation_mm=0.0))
    f = float(clip.K[0, 0])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rng = np.random.default_rng(0)
    pts, circles = [], []
    for i, T_wc in enumerate(clip.T_wc):
        circle = (u - (W - 1) / 2) ** 2 + (v - (H - 1) / 2) ** 2 <= (18.0 + 2.0 * i) ** 2  # the view widens
        z = clip.depth[i].astype(np.float64)
        cam = np.stack([(u - W / 2) / f * z, (v - H / 2) / f * z, z], -1)
        junk = np.stack([rng.uniform(-80, 80, (H, W)), rng.uniform(-80, 80, (H, W)), rng.uniform(30, 150, (H, W))], -1)
        cam = np.where(circle[..., None], cam, junk)
        pts.append(cam @ T_wc[:3, :3].T + T_wc[:3, 3])
        circles.append(circle)
    frames = clip.left.copy()
    circles = np.stack(circles)
    frames[~circles] = 0
    return SimpleNamespace(
        f=f, T_wc=clip.T_wc, pts=np.stack(pts).astype(np.float32), frames=list(frames), bright=list(clip.left),
        circles=circles,
    )  # fmt: skip


def _run(scene, frames=None, **kwargs) -> list:
    rec = Reconstructor(GroundTruthModel(scene.pts), "append_all", flow=None, **kwargs)
    try:
        return rec.run(scene.frames if frames is None else frames)
    finally:
        rec.close()


def _errors(scene, results) -> tuple[float, float]:
    """Relative focal error and the largest camera-centre error (mm) over the clip."""
    f_err = abs(results[0].K[0, 0] / scene.f - 1)
    t_err = max(float(np.linalg.norm(r.T_wc[:3, 3] - scene.T_wc[r.index][:3, 3])) for r in results)
    return f_err, t_err


@pytest.mark.parametrize("pnp", [{}, {"backend": "gauss_newton"}], ids=["pycolmap", "gauss_newton"])
def test_out_of_view_points_never_reach_K_or_T_wc(scene, pnp):
    masked = _run(scene, pnp=pnp)
    f_err, t_err = _errors(scene, masked)
    assert f_err < 0.01 and t_err < 0.01
    np.testing.assert_allclose(masked[0].K[:2, 2], [W / 2, H / 2])
    for r in masked:
        rot = r.T_wc[:3, :3].T @ scene.T_wc[r.index][:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1))) < 0.05
    # the same pointmaps with every pixel counted: the surround's junk pulls the focal and the cameras off
    f_all, t_all = _errors(scene, _run(scene, pnp=pnp, fov=False))
    assert f_all > 0.03 and f_all > 10 * f_err
    assert t_all > 0.5 and t_all > 10 * t_err


def test_each_frame_carries_its_own_mask_and_pipeline_matches(scene):
    seq = _run(scene)
    piped = _run(scene, pipeline=True)
    assert [r.index for r in seq] == [r.index for r in piped] == list(range(len(scene.frames)))
    for r, p in zip(seq, piped):
        # the mask as it stood when the frame arrived (later frames widen it), sequential and pipelined alike
        expected = detect_fov(scene.frames[: r.index + 1])
        np.testing.assert_array_equal(r.fov, expected)
        np.testing.assert_array_equal(p.fov, expected)
        assert not (r.fov & ~scene.circles[r.index]).any()  # never a pixel of the black surround
        assert r.fov.sum() > 0.7 * scene.circles[r.index].sum()
        for key in ("K", "T_wc", "depth", "conf"):
            np.testing.assert_array_equal(getattr(r, key), getattr(p, key), err_msg=f"frame {r.index} {key}")
        # outputs: conf 0 and depth NaN exactly outside, untouched inside
        assert np.isnan(r.depth[~r.fov]).all() and np.isfinite(r.depth[r.fov]).all()
        assert (r.conf[~r.fov] == 0).all() and (r.conf[r.fov] == CONF_INSIDE).all()
    assert seq[0].fov.sum() < seq[-1].fov.sum()


def _today(scene, frames) -> list[dict]:
    """The camera recovery without a field of view, written out from its parts (every pixel counts)."""
    pts = torch.from_numpy(scene.pts)
    K = intrinsics_from_pointmap(pts[:1], principal_point=UNRECORDED_PRINCIPAL_POINT)
    out = []
    for i in range(len(frames)):
        T_wc = pose_from_pointmap(pts[i : i + 1], K)
        depth = depth_from_global(pts[i : i + 1], T_wc)[0].float().numpy()
        out.append({"K": K[0].numpy(), "T_wc": T_wc[0].numpy(), "depth": depth, "conf": np.full((H, W), CONF_INSIDE)})
    return out


def test_fov_false_is_todays_behaviour_and_no_surround_changes_nothing(scene):
    ref = _today(scene, scene.frames)
    runs = {
        "fov=False, painted": _run(scene, fov=False),
        "fov=True, no surround": _run(scene, frames=scene.bright),  # the mask is the whole frame
    }
    for name, results in runs.items():
        for r, want in zip(results, ref, strict=True):
            for key, value in want.items():
                np.testing.assert_array_equal(getattr(r, key), value, err_msg=f"{name} frame {r.index} {key}")
            np.testing.assert_array_equal(r.pts3d_world, scene.pts[r.index])
    assert all(r.fov is None for r in runs["fov=False, painted"])
    assert all(r.fov.all() for r in runs["fov=True, no surround"])


def test_options_thread_fov_through_and_reject_unknown_params(scene, tmp_path):
    model = GroundTruthModel(scene.pts)
    rec = build_reconstructor(model, ReconstructorOptions(policy="append_all", flow=None, fov=False))
    assert rec.fov is False
    rec = build_reconstructor(model, ReconstructorOptions(policy="append_all", flow=None, fov_params={"dark_dn": 0}))
    assert rec.fov and rec.fov_params.dark_dn == 0
    assert all(r.fov.all() for r in rec.run(scene.frames[:3]))  # no pixel is darker than 0: nothing is outside
    with pytest.raises(ValueError, match=r"fov_params: unknown key\(s\) \['dark_level'\].*dark_dn"):
        build_reconstructor(model, ReconstructorOptions(policy="append_all", flow=None, fov_params={"dark_level": 5}))
    with pytest.raises(ValueError, match=r"fov_params: unknown key\(s\) \['blur'\]"):  # the CLI, before any frame
        for i in range(2):  # a readable input (checked first): the bad option is what is wrong
            cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((16, 16, 3), np.uint8))
        main([f"input={tmp_path}", "random_init=true", "model=tiny", "flow=null", "fov_params.blur=3"])


def test_reset_forgets_the_previous_streams_view(scene):
    rec = Reconstructor(GroundTruthModel(scene.pts), "append_all", flow=None)
    assert all(r.fov.all() for r in rec.run(scene.bright[:3]))
    # a running estimator would still remember the lit corners of the bright stream and see no surround at all
    again = rec.run(scene.frames[:3])
    np.testing.assert_array_equal(again[0].fov, detect_fov(scene.frames[:1]))


def test_written_outputs_drop_the_surround(scene, tmp_path):
    results = _run(scene)
    meta = save_results(results, tmp_path, conf_thresh=1.5, ply_stride=2, images=False)
    assert meta["fov_inside_fraction"] == pytest.approx(results[-1].fov.mean())
    assert meta["ply_points"] == sum(int(r.fov[::2, ::2].sum()) for r in results)
    depth = np.stack([np.load(tmp_path / "depth" / f"{r.index:06d}.npy") for r in results])
    assert np.isnan(depth[~np.stack([r.fov for r in results])]).all()


class _Spy(AppendAllMemory):
    """Records the confidence each written frame carries into the memory."""

    def reset(self) -> None:
        super().reset()
        self.confs = []

    def write(self, key, value, frame) -> None:
        self.confs.append(frame.conf.clone())
        super().write(key, value, frame)


def test_the_memory_sees_zero_confidence_outside_the_field_of_view():
    torch.manual_seed(0)
    model = Endo3R(ModelConfig.tiny()).eval()
    h, w = model.cfg.img_size
    v, u = np.mgrid[0:h, 0:w]
    circle = torch.from_numpy((u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2 <= (0.4 * w) ** 2)[None]
    imgs = torch.rand(3, 1, 3, h, w) * 2 - 1
    spy = _Spy()
    state = model.init_stream(spy)
    outs = [model.stream_step(state, img, valid=circle) for img in imgs]
    assert len(spy.confs) == 2
    for out, conf in zip(outs[1:], spy.confs):
        assert (conf[~circle] == 0).all()
        assert torch.equal(conf[circle], out.conf[circle])
        assert (out.conf > 1).all()  # what the caller gets is the network's confidence, unchanged
    before = state.next_index
    with pytest.raises(ValueError, match=r"valid must be \(B, H, W\) bool"):
        model.stream_step(state, imgs[0], valid=circle.float())
    assert state.next_index == before  # a refused frame leaves the stream as it was


def test_the_memory_gets_each_frames_own_mask_written_one_step_later():
    # frame t's tokens are written at step t+1: its own mask must go with them, not the mask of frame t+1
    torch.manual_seed(0)
    model = Endo3R(ModelConfig.tiny()).eval()
    h, w = model.cfg.img_size
    v, u = np.mgrid[0:h, 0:w]
    r2 = (u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2
    masks = [torch.from_numpy(r2 <= (f * w) ** 2)[None] for f in (0.25, 0.35, 0.45, 0.55)]  # each frame differs
    spy = _Spy()
    state = model.init_stream(spy)
    with torch.no_grad():
        for mask in masks:
            model.stream_step(state, torch.rand(1, 3, h, w) * 2 - 1, valid=mask)
    assert [c.shape for c in spy.confs] == [(1, h, w)] * 3
    for t, conf in enumerate(spy.confs):
        assert torch.equal(conf == 0, ~masks[t]), f"frame {t} went into the memory with another frame's mask"
