"""The pipelined online loop (`Reconstructor(pipeline=True)`): same results, worker errors, reset, the memory check."""

import logging
import threading

import numpy as np
import pytest
import torch

from endo3r.backends.optical_flow import make_flow_backend
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.frames import fit_image
from endo3r.model import Endo3R, ModelConfig, build_policy
from endo3r.model.cameras import depth_from_global, intrinsics_from_pointmap, pose_from_pointmap
from endo3r.model.endo3r import normalize_image
from endo3r.options import ReconstructorOptions, build_reconstructor
from endo3r.reconstruct import Reconstructor

# Memory sized so that the spatial buffer fills and prunes within the clip (20 tokens per tiny frame).
ENDO3R = {"spatial_capacity": 60, "sim_thresh": 1.1}


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return Endo3R(ModelConfig.tiny()).eval()


@pytest.fixture(scope="module")
def clip():
    """Rigid tissue, a moving instrument: the uncertainty check has something to remove."""
    cfg = SyntheticConfig(
        num_frames=10, width=160, height=128, rig="rectified", deformation_mm=0.0, instrument_phase=0.3
    )
    return list(generate(cfg).left)


def _run(rec: Reconstructor, frames) -> list:
    try:
        return rec.run(frames)
    finally:
        rec.close()


def _assert_same(a: list, b: list, exact: bool = False) -> None:
    assert [r.index for r in a] == [r.index for r in b]
    for ra, rb in zip(a, b):
        for key in ("pts3d_world", "conf", "depth", "T_wc", "K"):
            x, y = getattr(ra, key), getattr(rb, key)
            if exact:
                np.testing.assert_array_equal(x, y, err_msg=f"frame {ra.index} {key}")
            else:
                np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5, err_msg=f"frame {ra.index} {key}")
        np.testing.assert_array_equal(ra.image, rb.image)
        assert ra.pose_ok == rb.pose_ok


def _reference_loop(model: Endo3R, policy, frames) -> list[dict]:
    """The sequential loop written out from its parts: network step, cameras of the returned frame, observe."""
    state, K, out = model.init_stream(policy), None, []

    def cameras(index, pts3d, frame):
        nonlocal K
        K = intrinsics_from_pointmap(pts3d.float(), principal_point=model.cfg.principal_point) if K is None else K
        T_wc = pose_from_pointmap(pts3d.float(), K)
        if frame is not None and frame.index == index:
            frame.T_wc, frame.K = T_wc.to(pts3d.dtype), K.to(pts3d.dtype)
            policy.observe(frame)
        out.append({"index": index, "pts3d_world": pts3d[0].numpy(), "T_wc": T_wc[0].numpy(), "K": K[0].numpy()})
        out[-1]["depth"] = depth_from_global(pts3d, T_wc)[0].float().numpy()

    with torch.no_grad():
        for image in frames:
            img = torch.from_numpy(fit_image(image, tuple(model.cfg.img_size)))[None]
            step = model.stream_step(state, normalize_image(img), img)
            if step is not None:
                cameras(step.index, step.pts3d, state.extras["last_frame_state"])
        cameras(state.last_target["index"], state.last_target["pts3d"], None)
    return out


def test_sequential_loop_is_the_default_and_unchanged(tiny, clip):
    policy = build_policy("endo3r", ENDO3R)
    policy.set_flow_fn(make_flow_backend("dis"))
    ref = _reference_loop(tiny, policy, clip)
    assert policy.stats["removed_tokens"] > 0  # the reference exercised the check
    rec = Reconstructor(tiny, "endo3r", ENDO3R, flow="dis")
    assert rec.pipeline is False and ReconstructorOptions().pipeline is False
    got = _run(rec, clip)
    assert [r.index for r in got] == [r["index"] for r in ref] == list(range(len(clip)))
    for r, e in zip(got, ref):
        for key in ("pts3d_world", "depth", "T_wc", "K"):
            np.testing.assert_array_equal(getattr(r, key), e[key], err_msg=f"frame {r.index} {key}")


@pytest.mark.parametrize("policy, flow", [("spann3r", None), ("endo3r", None)])
def test_pipeline_without_the_check_matches_sequential(tiny, clip, policy, flow):
    params = ENDO3R if policy == "endo3r" else {}
    seq = _run(Reconstructor(tiny, policy, params, flow=flow), clip)
    rec = Reconstructor(tiny, policy, params, flow=flow, pipeline=True)
    # results come two frames behind: None on the first two steps, then frames in order, two left for flush
    returned = [rec.step(image) for image in clip]
    assert returned[0] is None and returned[1] is None
    tail = [rec.flush(), rec.flush()]
    assert rec.flush() is None
    rec.close()
    _assert_same(seq, [r for r in returned[2:]] + tail, exact=True)


@pytest.mark.parametrize("temporal_frames", [2, 4])
def test_pipeline_endo3r_dis_removes_tokens_bounded_and_matches_sequential(tiny, clip, temporal_frames):
    params = {**ENDO3R, "temporal_frames": temporal_frames}
    seq_rec = Reconstructor(tiny, "endo3r", params, flow="dis")
    seq = _run(seq_rec, clip)
    dis = make_flow_backend("dis")
    threads = []
    rec = Reconstructor(
        tiny, "endo3r", params, flow=lambda a, b: threads.append(threading.current_thread()) or dis(a, b), pipeline=True
    )
    got = []
    for image in clip:
        if (r := rec.step(image)) is not None:
            got.append(r)
        assert rec.policy.num_tokens <= rec.policy.capacity
    while (r := rec.flush()) is not None:
        got.append(r)
    rec.close()
    assert [r.index for r in got] == list(range(len(clip)))
    assert all(np.isfinite(r.pts3d_world).all() and np.isfinite(r.T_wc).all() for r in got)
    stats = rec.policy.stats
    assert stats["removed_tokens"] > 0 and stats["checked_tokens"] > 0
    assert rec.policy.num_spatial_tokens <= params["spatial_capacity"]
    # the flow of the check ran off the calling thread
    assert threads and all(t is not threading.main_thread() for t in threads)
    # the temporal buffer waits for each frame's check, so the delayed check changes no read (class docstring)
    assert stats == seq_rec.policy.stats
    _assert_same(seq, got)


def test_pipeline_temporal_frames_1_is_warned(tiny, caplog):
    with caplog.at_level(logging.WARNING, logger="endo3r.reconstruct"):
        Reconstructor(tiny, "endo3r", {"temporal_frames": 1}, flow=None, pipeline=True).close()
    assert "temporal_frames >= 2" in caplog.text


def test_worker_exception_surfaces_and_reset_recovers(tiny, clip):
    calls = {"n": 0, "fail": True}
    dis = make_flow_backend("dis")

    def flaky(a, b):
        calls["n"] += 1
        if calls["fail"] and calls["n"] == 2:
            raise RuntimeError("flow backend exploded")
        return dis(a, b)

    rec = Reconstructor(tiny, "endo3r", ENDO3R, flow=flaky, pipeline=True)
    with pytest.raises(RuntimeError, match="flow backend exploded"):
        for image in clip:
            rec.step(image)
    with pytest.raises(RuntimeError, match="call reset"):
        rec.step(clip[0])
    with pytest.raises(RuntimeError, match="call reset"):
        rec.flush()
    calls["fail"] = False
    got = _run(rec, clip)  # run() resets first
    assert [r.index for r in got] == list(range(len(clip)))


def test_camera_exception_on_the_worker_propagates(tiny, clip, monkeypatch):
    rec = Reconstructor(tiny, "spann3r", flow=None, pipeline=True)

    def broken(*args, **kwargs):
        raise ZeroDivisionError("pnp broke")

    monkeypatch.setattr("endo3r.reconstruct.pose_from_pointmap", broken)
    rec.step(clip[0])
    rec.step(clip[1])  # frame 0 goes to the worker
    with pytest.raises(ZeroDivisionError, match="pnp broke"):
        rec.step(clip[2])
    rec.close()


def test_reset_mid_stream_discards_in_flight_work(tiny, clip):
    fresh = _run(Reconstructor(tiny, "endo3r", ENDO3R, flow="dis", pipeline=True), clip)
    rec = Reconstructor(tiny, "endo3r", ENDO3R, flow="dis", pipeline=True)
    for image in clip[:5]:
        rec.step(image)
    assert rec._pending is not None  # a frame is in flight
    rec.reset()
    assert rec.policy.num_tokens == 0 and rec.flush() is None
    _assert_same(fresh, _run(rec, clip), exact=True)


def test_options_switch_the_pipeline_on(tiny):
    rec = build_reconstructor(tiny, ReconstructorOptions(random_init=True, policy="spann3r", pipeline=True))
    assert rec.pipeline is True
    rec.close()


@pytest.mark.parametrize("pipeline", [False, True])
def test_a_lost_camera_is_not_used_by_the_uncertainty_check(tiny, clip, monkeypatch, pipeline):
    """Frame 4's PnP fails: the loop keeps frame 3's camera for its outputs, but the check of the pairs 3->4 and
    4->5 is skipped rather than judging tokens by that stale pose (which would flag static tissue as moving)."""
    params = {**ENDO3R, "temporal_frames": 4}
    dis = make_flow_backend("dis")

    def run(fail_at):
        calls = []
        real = pose_from_pointmap
        seen = []

        def pnp(pts3d, K, **kw):
            seen.append(None)
            # frame k's cameras are the k-th call (frame 0's included): the failing frame raises like RANSAC does
            if len(seen) - 1 == fail_at:
                raise ValueError("too few inliers")
            return real(pts3d, K, **kw)

        monkeypatch.setattr("endo3r.reconstruct.pose_from_pointmap", pnp)
        rec = Reconstructor(tiny, "endo3r", params, flow=lambda a, b: calls.append(1) or dis(a, b), pipeline=pipeline)
        return _run(rec, clip), len(calls), rec.policy.stats

    ref, ref_calls, ref_stats = run(fail_at=None)
    got, got_calls, stats = run(fail_at=4)
    assert [r.pose_ok for r in got] == [k != 4 for k in range(len(clip))]
    np.testing.assert_array_equal(got[4].T_wc, got[3].T_wc)  # the output keeps the previous camera
    assert got_calls == ref_calls - 2  # no flow (and no Sampson mask) for the two pairs that involve frame 4
    assert stats["checked_tokens"] == ref_stats["checked_tokens"] - 2 * 20  # 20 tokens per tiny frame
