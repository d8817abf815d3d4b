"""What the streaming API hands out is the caller's: results never share memory with the memory policy or the
Reconstructor's own state, `flush()` mid-stream gives a provisional result and the stream goes on, and a frame
`Endo3R.stream_step` refuses does not advance the stream's frame index.

Tiny config with random weights (fixed seed) on a 6-frame synthetic clip at the model resolution 64x80. Every check
compares against a clean run of the same frames, bit for bit (one CPU thread, deterministic).
"""

import numpy as np
import pytest
import torch

from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.model import AppendAllMemory, Endo3R, ModelConfig
from endo3r.reconstruct import FrameResult, Reconstructor

H, W = 64, 80
FIELDS = ("pts3d_world", "conf", "depth", "K", "T_wc", "image")
# sim_thresh > 1 admits every frame to the spatial buffer; 2 temporal frames let frames leave it within the clip; at
# 8 px the check removes about half of the tokens of this clip, so a changed image changes which
POLICY_PARAMS = {
    "endo3r": {"sim_thresh": 1.1, "temporal_frames": 2, "sampson_thresh_px": 8.0},
    "endo3r_released": {"sim_thresh": 1.1, "temporal_frames": 1},
}


@pytest.fixture(scope="module")
def tiny():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    return Endo3R(ModelConfig.tiny()).eval()


@pytest.fixture(scope="module")
def frames():
    return list(generate(SyntheticConfig(num_frames=6, width=W, height=H, seed=0)).left)


def _content_flow(img0: np.ndarray, img1: np.ndarray) -> np.ndarray:
    """A flow that depends on every pixel of both images, so an edited image changes the uncertainty check."""
    diff = img0[..., :2].astype(np.float32) - img1[..., :2].astype(np.float32)
    return diff / 16.0


def _surround(frame: np.ndarray) -> np.ndarray:
    """The frame inside an endoscope's image circle, black around it (a field-of-view mask that is not all True)."""
    v, u = np.mgrid[0:H, 0:W]
    out = frame.copy()
    out[(u - (W - 1) / 2) ** 2 + (v - (H - 1) / 2) ** 2 > 28.0**2] = 0
    return out


def _rec(model, policy: str, pipeline: bool, fov: bool = False) -> Reconstructor:
    # gauss_newton is warm-started from the previous T_wc, so an aliased T_wc would change the next frame's pose
    return Reconstructor(
        model,
        policy,
        dict(POLICY_PARAMS[policy]),
        flow=_content_flow,
        fov=fov,
        pnp={"backend": "gauss_newton"},
        pipeline=pipeline,
    )


def _snapshot(r: FrameResult) -> dict:
    fov = None if r.fov is None else r.fov.copy()
    return {"index": r.index, "fov": fov, **{k: np.array(getattr(r, k), copy=True) for k in FIELDS}}


def _vandalise(r: FrameResult) -> None:
    """What a caller may do to its result: draw on the image, change units, overwrite in place."""
    r.image[...] = 0
    r.pts3d_world *= 1000.0
    r.conf[...] = 0.0
    r.depth *= 1000.0
    r.K[:2] *= 2.0
    r.T_wc[:3, 3] += 100.0
    r.T_wc[:3, :3] = np.eye(3)[::-1]
    if r.fov is not None:
        r.fov[...] = False


def _assert_same(got: list[dict], want: list[dict]) -> None:
    assert [g["index"] for g in got] == [w["index"] for w in want]
    for g, w in zip(got, want):
        for key in (*FIELDS, "fov"):
            np.testing.assert_array_equal(g[key], w[key], err_msg=f"frame {g['index']} {key}")


def _feed(rec: Reconstructor, frames, edit: bool) -> list[dict]:
    out = []
    for frame in [*frames, None]:
        results = [rec.step(frame)] if frame is not None else list(iter(rec.flush, None))
        for r in results:
            if r is not None:
                out.append(_snapshot(r))
                if edit:
                    _vandalise(r)
    rec.close()
    return out


@pytest.mark.parametrize("pipeline", [False, True], ids=["sequential", "pipelined"])
@pytest.mark.parametrize("policy", ["endo3r", "endo3r_released"])
def test_editing_every_returned_array_in_place_changes_no_later_result(tiny, frames, policy, pipeline):
    clean = _feed(_rec(tiny, policy, pipeline), frames, edit=False)
    edited = _feed(_rec(tiny, policy, pipeline), frames, edit=True)
    assert [r["index"] for r in clean] == list(range(len(frames)))
    _assert_same(edited, clean)


@pytest.mark.parametrize("pipeline", [False, True], ids=["sequential", "pipelined"])
def test_results_share_memory_with_no_kept_state(tiny, frames, pipeline):
    rec = _rec(tiny, "endo3r", pipeline)
    results = [r for f in frames[:4] if (r := rec.step(f)) is not None]
    assert results and rec.policy.temporal
    kept = [t.numpy() for e in rec.policy.temporal for t in (e.frame.image, e.frame.pts3d_world, e.frame.conf)]
    kept += [rec.K.numpy(), rec._last_T_wc.numpy()]
    rec.close()
    for r in results:
        for key in FIELDS:
            assert not any(np.shares_memory(getattr(r, key), t) for t in kept), f"frame {r.index} {key}"


@pytest.mark.parametrize("fov", [False, True], ids=["all_pixels", "scope_circle"])
@pytest.mark.parametrize("pipeline", [False, True], ids=["sequential", "pipelined"])
def test_step_after_flush_goes_on_and_ends_as_a_run_without_the_flush(tiny, frames, pipeline, fov):
    frames = [_surround(f) for f in frames] if fov else frames
    want = _feed(_rec(tiny, "endo3r", pipeline, fov), frames, edit=False)
    short = _feed(_rec(tiny, "endo3r", pipeline, fov), frames[:3], edit=False)  # a stream that ends at frame 2
    assert all((r["fov"] is not None and not r["fov"].all()) == fov for r in want)

    rec = _rec(tiny, "endo3r", pipeline, fov)
    got = [r for f in frames[:3] if (r := rec.step(f)) is not None]
    got += list(iter(rec.flush, None))  # a UI shows the newest frame now
    assert rec.flush() is None  # nothing new since: no endless repeat of the provisional result
    # the next fit starts from the last final frame's K and camera (frame 1's), not the provisional frame 2's
    np.testing.assert_array_equal(rec._last_T_wc[0].numpy(), got[-2].T_wc)
    np.testing.assert_array_equal(rec.K[0].numpy(), got[-2].K)
    before = [_snapshot(r) for r in got]
    _assert_same(before[-1:], short[-1:])  # the provisional result is what a stream ending there gives
    _vandalise(got[-1])  # and it is the caller's too
    later = [r for f in frames[3:] if (r := rec.step(f)) is not None] + list(iter(rec.flush, None))
    rec.close()
    # frame 2 comes twice: provisionally from the flush, final from a later step
    assert [r.index for r in got + later] == [0, 1, 2, 2, 3, 4, 5]
    assert [r.provisional for r in got + later] == [False, False, True, False, False, False, True]
    _assert_same(before[:-1] + [_snapshot(r) for r in later], want)


@pytest.mark.parametrize("pipeline", [False, True], ids=["sequential", "pipelined"])
def test_the_cameras_of_a_frame_change_the_stream_only_once_its_result_is_final(tiny, frames, pipeline):
    rec = _rec(tiny, "endo3r", pipeline)
    assert rec.step(frames[0]) is None
    if pipeline:
        assert rec.step(frames[1]) is None
        rec._pending.result()  # the worker has fitted frame 0's cameras, its result is not collected yet
        assert rec.K is None  # before: the worker thread set the stream's K (and camera) itself
        first = rec.flush()
    else:
        first = rec.step(frames[1])
    assert first.index == 0 and not first.provisional
    K, T_wc = rec.K, rec._last_T_wc
    np.testing.assert_array_equal(K[0].numpy(), first.K)
    np.testing.assert_array_equal(T_wc[0].numpy(), first.T_wc)
    last = rec.state.last_target  # frame 1's target-branch pointmap, what a flush fits
    cams = rec._cameras(last["index"], last["pts3d"], last["conf"])
    assert rec.K is K and rec._last_T_wc is T_wc  # a provisional fit leaves the stream's K and camera alone
    assert cams.K is K and cams.T_wc is not T_wc  # a fresh camera (a failed fit's is a copy of the last)
    provisional = rec.flush()
    assert provisional.provisional and rec.K is K and rec._last_T_wc is T_wc
    np.testing.assert_array_equal(provisional.T_wc, cams.T_wc[0].numpy())
    rec.close()


def test_a_refused_frame_does_not_advance_the_stream_index(tiny):
    torch.manual_seed(1)
    a, bad, c = torch.rand(1, 3, H, W) * 2 - 1, torch.rand(1, 3, H // 2, W) * 2 - 1, torch.rand(1, 3, H, W) * 2 - 1
    state = tiny.init_stream(AppendAllMemory())
    with torch.no_grad():
        assert tiny.stream_step(state, a) is None
        feat = state.feat
        with pytest.raises(ValueError, match=r"frame 1: size \(32, 80\) differs"):
            tiny.stream_step(state, bad)
        assert state.next_index == 1 and state.feat is feat  # the refused frame changed nothing
        out = tiny.stream_step(state, c)
    assert out.index == 0 and state.next_index == 2
    assert state.last_target["index"] == 1 and state.extras["last_frame_state"].index == 0
