"""Pins of core model behaviour the other model tests leave open: the matched-fraction gate of the Sampson token
rule, that a removed spatial token takes no part in a read, that the check of frame t-1 uses frame t-1's pose for
frame t-1 (on a motion with enough rotation to tell the two orders apart), and `stream_step`'s data flow."""

import numpy as np
import torch

from endo3r.model import Endo3R, ModelConfig
from endo3r.model.memory import AppendAllMemory, FrameState, memory_attention
from endo3r.model.memory_endo3r import FLOW_EXTRA_KEY, Endo3RMemory, sampson_token_mask

PATCH = 16
H = W = 32
K_NP = np.array([[30.0, 0.0, 16.0], [0.0, 30.0, 16.0], [0.0, 0.0, 1.0]])


def _identity_reader(q, k, v, **kw):
    ident = lambda x: x  # noqa: E731
    return memory_attention(q, k, v, ident, ident, ident, **kw)


def test_sampson_rule_keeps_a_token_with_too_few_matched_pixels_unjudged():
    """A pure x baseline makes every epipolar line a row, so a vertical displacement violates the constraint."""
    K = torch.as_tensor(K_NP)[None]
    T0 = torch.eye(4, dtype=torch.float64)[None]
    T1 = T0.clone()
    T1[0, 0, 3] = 2.0
    flow = torch.zeros(1, H, W, 2, dtype=torch.float64)
    flow[0, :16, :16, 0] = 200.0  # token 0: its matches leave the image ...
    flow[0, 3, :10] = torch.tensor([0.0, 9.0])  # ... but for 10 of 256 pixels (4 %), 9 px across their row
    flow[0, 16:, 16:, 1] = 9.0  # token 3: every pixel matched, every one 9 px across its row
    removed = sampson_token_mask(flow, T0, T1, K, patch=PATCH, thresh_px=2.0, min_matched=0.25)
    assert removed[0].tolist() == [False, False, False, True]  # token 0 is kept: 4 % matched < 25 %
    # the same token with the gate opened is judged and removed: the gate, not its pixels, kept it above
    removed = sampson_token_mask(flow, T0, T1, K, patch=PATCH, thresh_px=2.0, min_matched=0.03)
    assert removed[0].tolist() == [True, False, False, True]


def _camera(t: int) -> np.ndarray:
    """T_wc of frame t: 0.08 rad of rotation and ~2 mm of translation per frame (a baseline with rotation, so that
    the pair's two orders give different epipolar geometry: with a pure translation they coincide)."""
    a = np.array([0.2, 1.0, 0.3]) / np.linalg.norm([0.2, 1.0, 0.3])
    ang = 0.08 * t
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx
    T[:3, 3] = [2.0 * t, 0.7 * t, 0.4 * t]
    return T


def _rigid_flow(T_wc0: np.ndarray, T_wc1: np.ndarray) -> np.ndarray:
    """(H, W, 2) exact forward flow of a rigid surface 40-60 mm in front of camera 0, into camera 1."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 50.0 + 6.0 * np.sin(u / 6.0) * np.cos(v / 5.0)
    cam0 = np.stack([(u - K_NP[0, 2]) / K_NP[0, 0] * z, (v - K_NP[1, 2]) / K_NP[1, 1] * z, z], -1)
    world = cam0 @ T_wc0[:3, :3].T + T_wc0[:3, 3]
    T_cw1 = np.linalg.inv(T_wc1)
    cam1 = world @ T_cw1[:3, :3].T + T_cw1[:3, 3]
    uv1 = cam1[..., :2] / cam1[..., 2:] * K_NP[[0, 1], [0, 1]] + K_NP[[0, 1], [2, 2]]
    return uv1 - np.stack([u, v], -1)


def _policy_after_rigid_stream(n_frames: int = 3, thresh_px: float = 0.5) -> Endo3RMemory:
    """Endo3R memory fed a 2-item batch: item 0 a rigid scene under its exact poses and flow, item 1 the same with
    token 0's flow pushed 8 px off (the check's positive control). Keys/values are random."""
    g = torch.Generator().manual_seed(0)
    params = Endo3RMemory.Params(temporal_frames=1, sim_thresh=1.1, attn_thresh=0.0, sampson_thresh_px=thresh_px)
    policy = Endo3RMemory(params)
    K = torch.as_tensor(K_NP)[None].repeat(2, 1, 1)
    for t in range(n_frames):
        fs = FrameState(
            index=t,
            image=None,
            pts3d_world=torch.zeros(2, H, W, 3),
            conf=torch.full((2, H, W), 2.0),
            grid=(H // PATCH, W // PATCH),
        )
        policy.write(torch.randn(2, 4, 8, generator=g), torch.randn(2, 4, 8, generator=g), fs)
        fs.T_wc, fs.K = torch.as_tensor(_camera(t))[None].repeat(2, 1, 1), K
        if t > 0:
            flow = torch.as_tensor(_rigid_flow(_camera(t - 1), _camera(t)))[None].repeat(2, 1, 1, 1)
            flow[1, :16, :16] += torch.tensor([8.0, -8.0], dtype=torch.float64)
            fs.extras[FLOW_EXTRA_KEY] = flow
        policy.observe(fs)
    return policy


def test_uncertainty_check_keeps_every_token_of_a_rigid_scene_under_its_poses():
    # 0.5 px: far above the exact flow's Sampson distance (~0), far below that of the pair's poses swapped
    policy = _policy_after_rigid_stream(thresh_px=0.5)
    assert policy.stats["checked_tokens"] == 2 * 2 * 4  # frames 0 and 1 checked, 2 items of 4 tokens
    assert policy.stats["removed_tokens"] == 2  # token 0 of item 1, in each checked frame: nothing else
    # frames 0 and 1 went to the spatial buffer (frame 2 waits in the temporal one for its successor)
    assert policy.frame_of.tolist() == [0, 0, 0, 0, 1, 1, 1, 1]
    assert policy.token_of.tolist() == [0, 1, 2, 3] * 2
    assert policy.alive.tolist() == [[True] * 8, [False, True, True, True] * 2]


def test_a_removed_spatial_token_takes_no_part_in_the_read():
    policy = _policy_after_rigid_stream()
    seen = {}

    def spy(q, k, v, **kw):
        out, attn = _identity_reader(q, k, v, **kw)
        seen.update(keys=k, values=v, attn=attn)
        return out, attn

    q = torch.randn(2, 4, 8, generator=torch.Generator().manual_seed(1))
    out = policy.read(q, spy)
    n_temporal = sum(e.key.shape[1] for e in policy.temporal)
    removed = n_temporal + torch.nonzero(policy.token_of == 0)[:, 0]  # token 0 of frames 0 and 1, in read order
    attn = seen["attn"]
    assert removed.numel() == 2 and attn.shape[-1] == n_temporal + 8
    assert torch.all(attn[1][:, removed] == 0)  # removed for item 1 only
    assert torch.all(attn[0][:, removed] > 0)
    # item 1 reads exactly what a memory without those slots would give
    keep = torch.ones(attn.shape[-1], dtype=torch.bool)
    keep[removed] = False
    expected, _ = _identity_reader(q[1:], seen["keys"][1:, keep], seen["values"][1:, keep])
    torch.testing.assert_close(out[1:], expected, rtol=0, atol=1e-6)


class _RecordingMemory(AppendAllMemory):
    """append_all that records what it is given: every write's (key, value, frame) and every read's query."""

    def reset(self) -> None:
        super().reset()
        self.writes, self.queries = [], []

    def write(self, key, value, frame):
        self.writes.append((key, value, frame))
        super().write(key, value, frame)

    def read(self, query, reader):
        self.queries.append(query)
        return super().read(query, reader)


def test_stream_step_writes_the_reference_pointmap_and_reads_with_the_previous_query():
    torch.manual_seed(0)
    model = Endo3R(ModelConfig.tiny()).eval()
    policy = _RecordingMemory()
    state = model.init_stream(policy)
    imgs = torch.rand(4, 1, 3, 32, 48, generator=torch.Generator().manual_seed(2)) * 2 - 1
    outs, queries_after = [], []
    with torch.no_grad():
        for img in imgs:
            out = model.stream_step(state, img)
            if out is not None:
                outs.append(out)
                queries_after.append(state.query.clone())
        assert len(outs) == len(policy.writes) == 3
        for out, (key, value, frame) in zip(outs, policy.writes):
            # frame t-1's memory entry: its own (reference-branch) pointmap, encoded, plus its key
            assert frame.index == out.index and torch.equal(frame.pts3d_world, out.pts3d)
            torch.testing.assert_close(value, model.encode_value(out.pts3d) + key, rtol=0, atol=1e-6)
    # step t (t >= 2) reads with the query made at step t-1 for its target frame, now the reference
    assert len(policy.queries) == 2
    for q, q_prev in zip(policy.queries, queries_after[:-1]):
        assert torch.equal(q, q_prev)
