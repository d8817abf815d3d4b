"""The `endo3r` and `endo3r_released` memory policies: uncertainty check, bounds, pruning, similarity admission."""

import cv2
import numpy as np
import pytest
import torch

from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.model.memory import FrameState, build_policy, memory_attention
from endo3r.model.memory_endo3r import (
    Endo3RMemory,
    Endo3RReleasedMemory,
    adaptive_sampson_threshold,
    pixel_sampson,
    sampson_token_mask,
    token_sampson,
    uncertainty_3d_distance,
)

PATCH = 16


@pytest.fixture(scope="module")
def clip():
    """Rectified (pinhole, undistorted) clip with a moving instrument; breathing off so the tissue is rigid."""
    cfg = SyntheticConfig(
        num_frames=8,
        width=160,
        height=128,
        rig="rectified",
        deformation_mm=0.0,
        instrument_phase=0.3,
        texture_face_px=64,
        vessel_trees=2,
    )
    return generate(cfg)


def _token_dynamic_fraction(dynamic: np.ndarray) -> torch.Tensor:
    """(H, W) bool mask -> (N,) fraction of instrument pixels per token."""
    d = torch.as_tensor(dynamic, dtype=torch.float64)[None, None]
    return torch.nn.functional.avg_pool2d(d, PATCH).reshape(-1)


def _perturb(T_wc: np.ndarray, rot_deg: float, trans_mm: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = T_wc.copy()
    for i in range(len(out)):
        out[i, :3, :3] = cv2.Rodrigues(rng.normal(0, np.deg2rad(rot_deg), 3))[0] @ out[i, :3, :3]
        out[i, :3, 3] += rng.normal(0, trans_mm, 3)
    return out


def _removal_rates(clip, T_wc: np.ndarray, thresh_px: float = 2.0) -> tuple[float, float]:
    """(instrument-token removal rate, static-token removal rate) of the check over every consecutive pair."""
    dyn, static = _rule_removal(clip, T_wc, thresh_px=thresh_px)
    assert dyn.numel() >= 20 and static.numel() >= 200  # the clip really has both kinds of tokens
    return float(dyn.mean()), float(static.mean())


def test_uncertainty_check_with_gt_poses(clip):
    T, K = torch.as_tensor(clip.T_wc), torch.as_tensor(clip.K)
    dist, matched = token_sampson(torch.as_tensor(clip.flow_fwd[0])[None], T[:1], T[1:2], K, patch=PATCH)
    frac = _token_dynamic_fraction(clip.dynamic[0])
    # rigid tissue under exact poses and flow satisfies the epipolar constraint (up to float32 flow rounding)
    assert torch.nan_to_num(dist[0, frac == 0]).max() < 1e-3
    assert dist.shape == matched.shape == (1, (128 // PATCH) * (160 // PATCH))
    dyn_rate, static_rate = _removal_rates(clip, clip.T_wc)
    assert dyn_rate > 0.8 and static_rate < 0.1


def test_uncertainty_check_degrades_gracefully_with_pose_noise(clip):
    """Camera steps are ~0.1 mm here, so 0.02 / 0.1 mm of position noise is 20 / 100 % of the baseline."""
    rates = [_removal_rates(clip, clip.T_wc)]
    for rot_deg, trans_mm in [(0.05, 0.02), (0.2, 0.1)]:
        rates.append(_removal_rates(clip, _perturb(clip.T_wc, rot_deg, trans_mm, seed=0)))
    (d0, s0), (d1, s1), (d2, s2) = rates
    assert d1 > 0.8 and s1 < 0.1  # small noise: same behaviour as exact poses
    assert abs(d1 - d0) < 0.1 and abs(s1 - s0) < 0.05
    assert d2 > 0.5 and s2 < 0.15  # large noise: weaker, but still separates instrument from tissue
    assert d2 - s2 < d0 - s0 + 0.05  # and the separation does not improve with noise


def _frame_states(clip, C=8, seed=0):
    """FrameStates for the clip with random keys/values; the pointmap is the GT one in world coordinates."""
    g = torch.Generator().manual_seed(seed)
    H, W = clip.depth.shape[1:]
    K = torch.as_tensor(clip.K)
    v, u = np.mgrid[0:H, 0:W]
    out = []
    for t in range(len(clip)):
        z = clip.depth[t]
        pts_cam = np.stack([(u - clip.K[0, 2]) / clip.K[0, 0] * z, (v - clip.K[1, 2]) / clip.K[1, 1] * z, z], -1)
        pts_w = pts_cam @ clip.T_wc[t][:3, :3].T + clip.T_wc[t][:3, 3]
        fs = FrameState(
            index=t,
            image=torch.as_tensor(clip.left[t])[None],
            pts3d_world=torch.as_tensor(pts_w, dtype=torch.float32)[None],
            conf=torch.full((1, H, W), 2.0),
            grid=(H // PATCH, W // PATCH),
        )
        key = torch.randn(1, fs.grid[0] * fs.grid[1], C, generator=g)
        out.append((fs, key, torch.randn(key.shape, generator=g)))
    return out, K


def test_policy_drops_instrument_tokens_from_spatial_memory(clip):
    frames, K = _frame_states(clip)
    lookup = {clip.left[t].tobytes(): clip.flow_fwd[t] for t in range(len(clip) - 1)}
    policy = Endo3RMemory(
        Endo3RMemory.Params(temporal_frames=2, sim_thresh=1.1), flow_fn=lambda a, b: lookup[a.tobytes()]
    )
    for fs, key, value in frames:
        policy.write(key, value, fs)
        fs.T_wc, fs.K = torch.as_tensor(clip.T_wc[fs.index])[None], K[None]
        policy.observe(fs)
        assert policy.num_tokens <= policy.capacity
    # after the last observe the temporal buffer holds the last 2 frames; every earlier one went to the spatial buffer
    admitted = sorted(set(policy.frame_of.tolist()))
    assert admitted == list(range(len(clip) - 2))
    n_dyn = n_dyn_kept = n_static = n_static_kept = 0
    for t in admitted:
        frac = _token_dynamic_fraction(clip.dynamic[t])
        kept = torch.zeros_like(frac, dtype=torch.bool)
        kept[policy.token_of[policy.frame_of == t]] = True
        n_dyn += int((frac >= 0.5).sum())
        n_dyn_kept += int(kept[frac >= 0.5].sum())
        n_static += int((frac == 0).sum())
        n_static_kept += int(kept[frac == 0].sum())
    assert n_dyn > 0 and n_dyn_kept / n_dyn < 0.2
    assert n_static_kept / n_static > 0.9
    assert policy.stats["removed_tokens"] > 0


def _tiny_frame(t, g, H=32, W=32, conf=None):
    conf_map = torch.full((1, H, W), 1.0 + float(conf if conf is not None else torch.rand(1, generator=g)))
    return FrameState(
        index=t,
        image=torch.zeros(1, H, W, 3, dtype=torch.uint8),
        pts3d_world=torch.randn(1, H, W, 3, generator=g),
        conf=conf_map,
        grid=(H // PATCH, W // PATCH),
    )


def _reader(q, k, v, **kw):
    ident = lambda x: x  # noqa: E731
    return memory_attention(q, k, v, ident, ident, ident, **kw)


@pytest.mark.parametrize("name", ["endo3r", "endo3r_released"])
def test_capacity_never_exceeded_over_500_frames(name):
    g = torch.Generator().manual_seed(0)
    params = {"temporal_frames": 3, "sim_thresh": 0.9}
    params.update({"spatial_capacity": 37} if name == "endo3r" else {"long_term_size": 37, "protect_additions": 2})
    policy = build_policy(name, params)
    policy.set_flow_fn(lambda a, b: np.zeros(a.shape[:2] + (2,), np.float32))
    T_wc = torch.eye(4, dtype=torch.float64)[None]
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]], dtype=torch.float64)[None]
    for t in range(500):
        fs = _tiny_frame(t, g)
        query = torch.randn(1, 4, 8, generator=g)
        policy.read(query, _reader)
        policy.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), fs)
        fs.T_wc, fs.K = T_wc.clone(), K
        fs.T_wc[0, 0, 3] = 0.5 * t  # a baseline, so the epipolar geometry is defined
        policy.observe(fs)
        assert 0 < policy.num_tokens <= policy.capacity
    assert policy.capacity == 37 + (4 if name == "endo3r" else 3) * 4
    assert policy.num_tokens >= 37  # it did fill up, so the bound was exercised


def test_topk_by_confidence():
    g = torch.Generator().manual_seed(1)
    policy = Endo3RMemory(
        Endo3RMemory.Params(temporal_frames=1, spatial_capacity=8, sim_thresh=1.1, uncertainty_check=False)
    )
    confs = [0.5, 3.0, 1.0, 4.0, 0.2, 2.0]
    for t, c in enumerate(confs):
        policy.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(t, g, conf=c))
    # frames 0..4 reached the spatial buffer; the two most confident of them (3 and 1) fill its 8 slots
    assert sorted(set(policy.frame_of.tolist())) == [1, 3]
    assert policy.num_spatial_tokens == 8


def test_similarity_check_skips_redundant_frames():
    g = torch.Generator().manual_seed(2)
    policy = Endo3RMemory(Endo3RMemory.Params(temporal_frames=1, uncertainty_check=False))
    key = torch.randn(1, 4, 8, generator=g)
    for t in range(3):
        policy.write(
            key + 0.01 * torch.randn(key.shape, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(t, g)
        )
    policy.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(3, g))
    policy.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(4, g))
    assert sorted(set(policy.frame_of.tolist())) == [0, 3]
    assert policy.stats["skipped_similar"] == 2


def test_removed_tokens_are_masked_per_batch_item():
    g = torch.Generator().manual_seed(3)
    policy = Endo3RMemory(Endo3RMemory.Params(temporal_frames=1, sim_thresh=1.1))
    frames = []
    for t in range(3):
        fs = _tiny_frame(t, g)
        fs = FrameState(
            index=t,
            image=None,
            pts3d_world=fs.pts3d_world.expand(2, -1, -1, -1),
            conf=fs.conf.expand(2, -1, -1),
            grid=fs.grid,
        )
        frames.append(fs)
        policy.write(torch.randn(2, 4, 8, generator=g), torch.randn(2, 4, 8, generator=g), fs)
        T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
        T[:, 0, 3] = float(t)
        fs.T_wc, fs.K = T, torch.tensor([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]], dtype=torch.float64).repeat(2, 1, 1)
        # an x translation makes every epipolar line a row: horizontal (or zero) flow is consistent with it
        flow = torch.zeros(2, 32, 32, 2)
        flow[0, ..., 0] = -1.0  # item 0: every pixel shifts along its row
        flow[1, :16, :16, 1] = 8.0  # item 1: token 0 moves vertically, across the epipolar lines
        fs.extras["flow_fwd_prev"] = flow
        policy.observe(fs)
    _, _, _, mask = policy._tokens()
    assert mask is not None
    spatial_alive = policy.alive[:, policy.frame_of == 0]
    assert spatial_alive[0].all() and not spatial_alive[1, 0] and spatial_alive[1, 1:].all()


def test_released_uncertainty_is_zero_on_rigid_tissue(clip):
    frames, _ = _frame_states(clip)
    fs0, fs1 = frames[0][0], frames[1][0]
    # flow from frame 1 back to frame 0 (the released code flows current -> reference): invert the forward flow
    # approximately by its value at the same pixel; exact for the slowly moving rigid tissue to ~0.01 px
    flow_10 = -torch.as_tensor(clip.flow_fwd[0])[None]
    u = uncertainty_3d_distance(flow_10, fs1.pts3d_world, fs0.pts3d_world)
    assert u.shape == (1, 128, 160) and float(u.min()) >= 0 and float(u.max()) <= 1
    dyn = torch.as_tensor(clip.dynamic[1] | clip.dynamic[0])
    assert float(u[0][dyn].mean()) > 10 * float(u[0][~dyn].mean())


def test_released_soft_weights_and_usage_pruning():
    g = torch.Generator().manual_seed(4)
    policy = Endo3RReleasedMemory(
        Endo3RReleasedMemory.Params(temporal_frames=1, long_term_size=8, sim_thresh=1.1, protect_additions=1)
    )
    favourite = torch.randn(1, 4, 8, generator=g) * 3
    policy.write(favourite, torch.randn(1, 4, 8, generator=g), _tiny_frame(0, g))
    for t in range(1, 8):
        # the query matches frame 0's keys, so frame 0 receives most of the attention at every read
        policy.read(favourite, _reader)
        policy.write(torch.randn(1, 4, 8, generator=g) * 0.1, torch.randn(1, 4, 8, generator=g), _tiny_frame(t, g))
        assert policy.num_tokens <= policy.capacity
    assert (policy.added_at == 0).sum() == 4  # the most-used frame survived every pruning
    _, _, w, _ = policy._tokens()
    assert torch.all(w == 1)  # no flow_fn: uncertainty 0, weight 1
    policy.u[:, :2] = 0.5
    _, _, w, _ = policy._tokens()
    assert torch.allclose(w[0, -8:-6], torch.tensor(0.1))  # clamp(exp(-10), 0.1, 1)


def test_build_policy_and_bad_input():
    p = build_policy("endo3r", {"sampson_thresh_px": 1.5})
    assert isinstance(p, Endo3RMemory) and p.params.sampson_thresh_px == 1.5
    with pytest.raises(ValueError, match="unknown parameter"):
        build_policy("endo3r", {"beta": 1.0})
    with pytest.raises(ValueError, match="temporal_frames"):
        build_policy("endo3r", {"temporal_frames": 0})
    g = torch.Generator().manual_seed(5)
    with pytest.raises(ValueError, match="patch_size"):
        p.write(torch.randn(1, 4, 8), torch.randn(1, 4, 8), _tiny_frame(0, g, H=32, W=40))


# ---- adaptive Sampson rules (`sampson_rule`) -------------------------------------------------------------------
@pytest.fixture(scope="module")
def static_clip():
    """The same rigid scene with no instrument: every pixel satisfies the epipolar constraint under GT inputs."""
    cfg = SyntheticConfig(
        num_frames=6,
        width=160,
        height=128,
        rig="rectified",
        deformation_mm=0.0,
        instrument=False,
        texture_face_px=64,
        vessel_trees=2,
    )
    return generate(cfg)


def _rule_removal(clip, T_wc: np.ndarray | None = None, **rule) -> tuple[torch.Tensor, torch.Tensor]:
    """Removal flags of instrument tokens (>= half instrument) and static tokens over every consecutive pair, under
    the poses `T_wc` (default: the clip's ground truth)."""
    T, K = torch.as_tensor(clip.T_wc if T_wc is None else T_wc), torch.as_tensor(clip.K)
    dyn, static = [], []
    for t in range(len(clip) - 1):
        remove = sampson_token_mask(
            torch.as_tensor(clip.flow_fwd[t])[None],
            T[t : t + 1],
            T[t + 1 : t + 2],
            K,
            patch=PATCH,
            valid=torch.as_tensor(~clip.occlusion[t])[None],
            **rule,
        )[0]
        frac = _token_dynamic_fraction(clip.dynamic[t])
        dyn.append(remove[frac >= 0.5])
        static.append(remove[frac == 0])
    return torch.cat(dyn).float(), torch.cat(static).float()


def test_adaptive_threshold_analytic():
    # 96 pixels at 0 px and 4 at 10 px: mean 0.4, population std sqrt(100 * 0.04 - 0.4^2) = sqrt(3.84)
    d = torch.zeros(2, 10, 10, dtype=torch.float64)
    d[:, 0, :4] = 10.0
    matched = torch.ones(2, 10, 10, dtype=torch.bool)
    matched[1] = False  # nothing to take statistics over: nothing may be flagged
    thr = adaptive_sampson_threshold(d, matched, "mean_3sigma", k=3.0, squared=False)
    assert float(thr[0]) == pytest.approx(0.4 + 3 * 3.84**0.5) and thr[1] == float("inf")
    # on d^2 (the released call): mean 4, std sqrt(0.04 * 1e4 - 16) = sqrt(384)
    thr_sq = adaptive_sampson_threshold(d, matched, "mean_3sigma", k=3.0)
    assert float(thr_sq[0]) == pytest.approx((4 + 3 * 384**0.5) ** 0.5)
    assert float(adaptive_sampson_threshold(d, matched, "median")[0]) == 0.0
    # the floor bounds the threshold from below only
    assert float(adaptive_sampson_threshold(d, matched, "median", floor_px=0.3)[0]) == 0.3
    assert float(adaptive_sampson_threshold(d, matched, "mean_3sigma", floor_px=0.3)[0]) == pytest.approx(
        float(thr_sq[0])
    )
    # unmatched pixels do not enter the statistics: the 10 px pixels alone have std 0
    only = torch.zeros_like(matched)
    only[0, 0, :4] = True
    assert float(adaptive_sampson_threshold(d, only, "mean_3sigma", squared=False)[0]) == pytest.approx(10.0)
    assert float(adaptive_sampson_threshold(d, only, "mean_3sigma")[0]) == pytest.approx(10.0)


def test_mean_3sigma_removes_instrument_tokens_far_more_often(clip):
    dyn, static = _rule_removal(clip, rule="mean_3sigma", squared=False)
    assert dyn.numel() >= 20 and static.numel() >= 200
    assert float(dyn.mean()) > 0.6 and float(static.mean()) < 0.02
    assert float(dyn.mean()) > 30 * max(float(static.mean()), 1e-3)
    # the released statistic on d^2 (the default) is dragged up by the instrument's own large distances (6 % of
    # the pixels carry the variance): it still separates, but keeps more of the instrument than the one in px
    dyn_sq, static_sq = _rule_removal(clip, rule="mean_3sigma")
    assert float(static_sq.mean()) < 0.02 and 0.2 < float(dyn_sq.mean()) < float(dyn.mean())


def test_adaptive_rules_on_a_static_clip_with_exact_flow(static_clip):
    for squared in (True, False):
        _, s_floor0 = _rule_removal(static_clip, rule="mean_3sigma", squared=squared)
        assert s_floor0.numel() >= 300 and float(s_floor0.mean()) <= 0.01  # flagged pixels are scattered
    for rule in ("mean_3sigma", "median"):
        _, s = _rule_removal(static_clip, rule=rule, floor_px=0.05)
        assert float(s.sum()) == 0, rule  # a floor above the float32 flow rounding: nothing is removed
    # the median flags half of every frame's pixels whatever the scene, so about half of the tokens go
    _, s_median = _rule_removal(static_clip, rule="median")
    assert 0.25 < float(s_median.mean()) < 0.75


def test_fixed_rule_is_the_default_and_matches_the_pooled_threshold(clip):
    assert Endo3RMemory.Params().sampson_rule == "fixed"
    T, K = torch.as_tensor(clip.T_wc), torch.as_tensor(clip.K)
    flow = torch.as_tensor(clip.flow_fwd[0])[None]
    default = sampson_token_mask(flow, T[:1], T[1:2], K, patch=PATCH, thresh_px=1.0)
    explicit = sampson_token_mask(flow, T[:1], T[1:2], K, patch=PATCH, thresh_px=1.0, rule="fixed", floor_px=9.0)
    # independent of the adaptive path: the pooled distance from the per-pixel map over matched pixels
    d, inside = pixel_sampson(flow, T[:1], T[1:2], K)
    num = torch.nn.functional.avg_pool2d((d * inside)[:, None], PATCH).reshape(1, -1)
    den = torch.nn.functional.avg_pool2d(inside[:, None].double(), PATCH).reshape(1, -1)
    expected = (den >= 0.25) & (num / den.clamp_min(1e-12) > 1.0)
    assert torch.equal(default, explicit) and torch.equal(default, expected) and int(default.sum()) > 0


@pytest.mark.parametrize("squared, max_kept", [(True, 0.7), (False, 0.4)])
def test_policy_with_mean_3sigma_drops_instrument_tokens(clip, squared, max_kept):
    frames, K = _frame_states(clip)
    lookup = {clip.left[t].tobytes(): clip.flow_fwd[t] for t in range(len(clip) - 1)}
    params = {"temporal_frames": 2, "sim_thresh": 1.1, "sampson_rule": "mean_3sigma", "sampson_squared": squared}
    policy = build_policy("endo3r", params)
    policy.set_flow_fn(lambda a, b: lookup[a.tobytes()])
    for fs, key, value in frames:
        policy.write(key, value, fs)
        fs.T_wc, fs.K = torch.as_tensor(clip.T_wc[fs.index])[None], K[None]
        policy.observe(fs)
    n_dyn = n_dyn_kept = n_static = n_static_kept = 0
    for t in sorted(set(policy.frame_of.tolist())):
        frac = _token_dynamic_fraction(clip.dynamic[t])
        kept = torch.zeros_like(frac, dtype=torch.bool)
        kept[policy.token_of[policy.frame_of == t]] = True
        n_dyn, n_dyn_kept = n_dyn + int((frac >= 0.5).sum()), n_dyn_kept + int(kept[frac >= 0.5].sum())
        n_static, n_static_kept = n_static + int((frac == 0).sum()), n_static_kept + int(kept[frac == 0].sum())
    assert n_dyn > 0 and n_dyn_kept / n_dyn < max_kept
    assert n_static_kept / n_static > 0.98


@pytest.mark.parametrize(
    "params, match",
    [
        ({"sampson_rule": "mean+3sigma"}, r"sampson_rule must be one of \['fixed', 'mean_3sigma', 'median'\]"),
        ({"sampson_k": -1.0}, "sampson_k"),
        ({"sampson_floor_px": -0.1}, "sampson_floor_px"),
        ({"sampson_token_frac": 1.0}, "sampson_token_frac"),
    ],
)
def test_bad_sampson_rule_parameters(params, match):
    with pytest.raises(ValueError, match=match):
        build_policy("endo3r", params)
    if "sampson_rule" in params:
        with pytest.raises(ValueError, match="sampson_rule must be one of"):
            sampson_token_mask(
                torch.zeros(1, 16, 16, 2),
                torch.eye(4)[None],
                torch.eye(4)[None],
                torch.eye(3),
                **{"rule": params["sampson_rule"]},
            )
