"""Pins of memory-policy behaviour the other memory tests leave open: the read-out's threshold, weighting and input
checks, the registry's errors, the documented defaults, Spann3R's redundancy and pruning rules, the endo3r policy's
admission, FIFO, capacity and batch ranking, the Sampson rules' boundaries, and the released policy's uncertainty."""

import math
from dataclasses import asdict

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from endo3r.model.memory import (
    POLICIES,
    AppendAllMemory,
    FrameState,
    MemoryPolicy,
    Spann3RMemory,
    build_policy,
    memory_attention,
    register_policy,
)
from endo3r.model.memory_endo3r import (
    FLOW_EXTRA_KEY,
    Endo3RMemory,
    Endo3RReleasedMemory,
    pixel_sampson,
    pool_tokens,
    sampson_token_mask,
    token_sampson,
    uncertainty_3d_distance,
)
from tests.model.test_memory_endo3r import PATCH, _reader, _tiny_frame
from tests.model.test_model_core_pins import K_NP
from tests.model.test_model_memory import _frame

H = W = 32  # _tiny_frame's image: a 2x2 token grid
K = torch.as_tensor(K_NP)[None]


def _ident(x):
    return x


def _x_baseline(tx: float = 2.0, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """(T_wc0, T_wc1): camera 1 translated along x, so every epipolar line is an image row."""
    T0 = torch.eye(4, dtype=torch.float64)[None].repeat(batch, 1, 1)
    T1 = T0.clone()
    T1[:, 0, 3] = tx
    return T0, T1


# ---- memory_attention ----------------------------------------------------------------------------------------------
def test_memory_attention_rejects_values_shaped_unlike_keys():
    with pytest.raises(ValueError, match="keys/values"):
        memory_attention(torch.zeros(1, 2, 4), torch.zeros(1, 3, 4), torch.zeros(1, 2, 4), _ident, _ident, _ident)


def test_memory_attention_logit_weight_multiplies_the_logits():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(1, 2, 4, generator=g), torch.randn(1, 3, 4, generator=g), torch.randn(1, 3, 4, generator=g))
    w = torch.tensor([[0.5, 1.0, 2.0]])
    out, attn = memory_attention(q, k, v, _ident, _ident, _ident, logit_weight=w)
    expected = (q @ k.transpose(1, 2) / 2.0 * w[:, None]).softmax(-1)
    torch.testing.assert_close(attn, expected)
    torch.testing.assert_close(out, expected @ v + q)


def test_memory_attention_keeps_a_weight_equal_to_the_threshold():
    # four identical keys: each weight is exactly 1/4; only weights *below* the threshold are zeroed
    q, v = torch.randn(1, 1, 4), torch.randn(1, 4, 4)
    out, attn = memory_attention(q, torch.ones(1, 4, 4), v, _ident, _ident, _ident, attn_thresh=0.25)
    assert torch.equal(attn, torch.full((1, 1, 4), 0.25))
    torch.testing.assert_close(out, v.mean(1, keepdim=True) + q)


def test_memory_attention_applies_a_threshold_as_small_as_spann3rs():
    # logits 10 and -10: the second key's weight is e^-20 ~ 2e-9 < 5e-4, so it is zeroed and the first renormalised
    q, k, v = torch.tensor([[[10.0]]]), torch.tensor([[[1.0], [-1.0]]]), torch.tensor([[[1.0], [3.0]]])
    out, attn = memory_attention(q, k, v, _ident, _ident, _ident, attn_thresh=5e-4)
    assert attn.tolist() == [[[1.0, 0.0]]] and out.tolist() == [[[11.0]]]
    _, raw = memory_attention(q, k, v, _ident, _ident, _ident)
    assert 0 < float(raw[0, 0, 1]) < 5e-4  # without the threshold the weight is there


def test_memory_attention_on_an_empty_memory_returns_the_query():
    q = torch.randn(2, 3, 4)
    out, attn = memory_attention(q, torch.zeros(2, 0, 4), torch.zeros(2, 0, 4), _ident, _ident, _ident)
    assert torch.equal(out, q) and attn.shape == (2, 3, 0)


# ---- the policy interface and the registry -------------------------------------------------------------------------
def test_read_hands_the_policy_threshold_to_the_reader():
    pol = build_policy("spann3r", {"attn_thresh": 0.01})
    pol.write(torch.randn(1, 6, 8), torch.randn(1, 6, 8), _frame(0))
    seen = {}

    def spy(q, k, v, **kw):
        seen.update(kw)
        return _reader(q, k, v, **kw)

    pol.read(torch.randn(1, 6, 8), spy)
    assert seen["attn_thresh"] == 0.01


def test_a_policy_without_an_attn_thresh_parameter_reads_without_threshold():
    class Bare(MemoryPolicy):
        def reset(self):
            self.k = None

        def write(self, key, value, frame):
            self.k = key

    assert Bare().attn_thresh == 0.0


def test_register_policy_refuses_a_class_that_is_not_a_memory_policy():
    try:
        with pytest.raises(TypeError, match="must subclass MemoryPolicy"):
            register_policy("_pin_not_a_policy")(type("Plain", (), {}))
    finally:
        POLICIES.pop("_pin_not_a_policy", None)


def test_unknown_policy_error_says_to_import_a_module_that_exists(monkeypatch):
    # memory_endo3r.py exists: with its registration undone, the hint is to import it, not to create a new module
    monkeypatch.delitem(POLICIES, "endo3r")
    with pytest.raises(ValueError, match="endo3r.model.memory_endo3r exists but is not imported"):
        build_policy("endo3r")


def test_append_all_capacity_is_its_max_tokens_guard():
    pol = build_policy("append_all", {"max_tokens": 12})
    pol.write(torch.randn(1, 12, 8), torch.randn(1, 12, 8), _frame(0))
    assert pol.capacity == 12 == pol.num_tokens


def test_documented_default_parameters():
    """The numbers the docstrings name: Spann3R's inference defaults and the released Endo3R code's."""
    assert asdict(Spann3RMemory.Params()) == dict(
        long_mem_size=4000, work_mem_frames=5, attn_thresh=5e-4, sim_thresh=0.95, protect_frames=None
    )
    assert asdict(Endo3RMemory.Params()) == dict(
        temporal_frames=4,
        spatial_capacity=20000,
        sim_thresh=0.92,
        sim_window=4,
        attn_thresh=1e-3,
        uncertainty_check=True,
        sampson_thresh_px=2.0,
        sampson_rule="fixed",
        sampson_k=3.0,
        sampson_squared=True,
        sampson_floor_px=0.0,
        sampson_token_frac=0.5,
        min_matched=0.25,
        patch_size=16,
    )
    assert asdict(Endo3RReleasedMemory.Params()) == dict(
        temporal_frames=4,
        long_term_size=20000,
        sim_thresh=0.92,
        sim_window=4,
        attn_thresh=1e-3,
        uncertainty_gain=20.0,
        weight_min=0.1,
        protect_additions=9,
        patch_size=16,
    )
    assert asdict(AppendAllMemory.Params()) == dict(max_tokens=65536, attn_thresh=0.0)


# ---- similarity admission (all three inference policies) -----------------------------------------------------------
@pytest.mark.parametrize("name", ["spann3r", "endo3r", "endo3r_released"])
@pytest.mark.parametrize("thresh, written", [(0.5, True), (0.4999, False)])
def test_a_frame_exactly_at_sim_thresh_is_written_and_one_just_over_it_is_not(name, thresh, written):
    """Only a frame *more* similar than sim_thresh is skipped, so one exactly at it is written: the cosine of
    (1, 0, 0, 0) and (1, 1, 1, 1) is exactly 0.5 in float32."""
    extra = {"uncertainty_check": False, "temporal_frames": 1} if name == "endo3r" else {}
    pol = build_policy(name, {"sim_thresh": thresh, **extra})
    a = torch.zeros(1, 4, 4)
    a[..., 0] = 1.0
    g = torch.Generator().manual_seed(0)
    for i, key in enumerate((a, torch.ones(1, 4, 4), -a)):  # -a: dissimilar to both (endo3r: pushes b out of the FIFO)
        pol.write(key, key, _tiny_frame(i, g))
    if name == "endo3r":
        assert pol.num_spatial_tokens == (8 if written else 4)
    else:
        assert pol.keys.shape[1] == (12 if written else 8)


@pytest.mark.parametrize("cls", [Spann3RMemory, Endo3RMemory, Endo3RReleasedMemory])
def test_similarity_check_decides_at_fp32_accuracy_on_few_bf16_tokens(cls):
    """With 4 tokens the per-token bf16 rounding of a normalisation does not average out (~1e-3 here), so the
    check must normalise in fp32 to decide correctly 2e-4 from the threshold."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(1, 4, 1024, generator=g)
    b = (a + 0.4 * torch.randn(1, 4, 1024, generator=g)).bfloat16()
    a = a.bfloat16()
    exact = (F.normalize(a.double(), dim=-1) * F.normalize(b.double(), dim=-1)).sum(-1).mean().item()
    frame = lambda i: FrameState(i, None, torch.zeros(1, 32, 32, 3), torch.ones(1, 32, 32), (2, 2))  # noqa: E731
    for thresh, admitted in ((exact + 2e-4, True), (exact - 2e-4, False)):
        extra = {"uncertainty_check": False, "temporal_frames": 1} if cls is Endo3RMemory else {}
        policy = cls(cls.Params(sim_thresh=thresh, **extra))
        for i, key in enumerate((a, b, a.clone())):
            policy.write(key, key, frame(i))
        stored = policy.num_spatial_tokens if cls is Endo3RMemory else policy.keys.shape[1]
        assert stored == (8 if admitted else 4), (cls.__name__, thresh, exact)


# ---- spann3r ---------------------------------------------------------------------------------------------------------
def test_spann3r_compares_a_new_frame_with_every_working_frame():
    pol = build_policy("spann3r", {"work_mem_frames": 2, "sim_thresh": 0.95, "long_mem_size": 100})
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(1, 6, 8, generator=g), torch.randn(1, 6, 8, generator=g)
    pol.write(a, a, _frame(0))
    pol.write(b, b, _frame(1))
    pol.write(a.clone(), a, _frame(2))  # frame 0 is the older of the 2 working frames: a repeat of it is redundant
    assert pol.n_written == 2 and pol.num_tokens == 12


def test_spann3r_working_frames_survive_whole_when_protect_frames_is_smaller():
    # protect_frames below work_mem_frames is raised to it: pruning keeps the working memory whole even though
    # frame 0, about to be pruned, received every read's attention
    pol = build_policy("spann3r", {"long_mem_size": 4, "work_mem_frames": 2, "sim_thresh": 2.0, "protect_frames": 0})
    g = torch.Generator().manual_seed(2)
    for i in range(3):
        pol.write(torch.randn(1, 6, 8, generator=g), torch.randn(1, 6, 8, generator=g), _frame(i))
        attn = torch.zeros(1, 1, pol.num_tokens)
        attn[0, 0, :6] = 1.0 / 6
        pol.on_read(attn)
    assert pol.frame_of.tolist() == [1] * 6 + [2] * 6


def _reads_favouring_totals(pol, g, n: int = 6) -> None:
    """Three frames of `n` tokens; frame 0 gets 0.3 per token over 4 reads (total 1.2, mean 0.3 per read), frame 1
    0.5 per token over 1 read (total 0.5, mean 0.5). The spatial tokens are the last ones of each read."""
    for i in range(3):
        pol.write(torch.randn(1, n, 8, generator=g), torch.randn(1, n, 8, generator=g), _frame(i))
        if i == 2:
            break
        for _ in range(3 if i == 0 else 1):
            attn = torch.zeros(1, 1, pol.num_tokens)
            m = pol.usage.shape[1]
            base = pol.num_tokens - m
            attn[0, 0, base : base + n] = 0.3
            attn[0, 0, base + n : base + 2 * n] = 0.5
            pol.on_read(attn)


def test_spann3r_prunes_by_mean_attention_per_read_not_total():
    pol = build_policy("spann3r", {"long_mem_size": 11, "work_mem_frames": 1, "sim_thresh": 2.0, "protect_frames": 1})
    _reads_favouring_totals(pol, torch.Generator().manual_seed(3))
    # 12 long-term tokens > 11: cut to the working frame 2 and the 5 best by mean attention, frame 1's
    assert int((pol.frame_of == 0).sum()) == 0 and int((pol.frame_of == 1).sum()) == 5
    assert int((pol.frame_of == 2).sum()) == 6


def test_released_prunes_by_mean_attention_per_read_not_total():
    pol = Endo3RReleasedMemory(
        Endo3RReleasedMemory.Params(temporal_frames=1, long_term_size=17, sim_thresh=1.1, protect_additions=1)
    )
    _reads_favouring_totals(pol, torch.Generator().manual_seed(3))
    # 18 spatial tokens > 17: the one dropped is frame 0's (mean 0.3), although its total exceeds frame 1's
    assert [int((pol.added_at == i).sum()) for i in range(3)] == [5, 6, 6]


def test_released_protects_exactly_the_last_protect_additions():
    pol = Endo3RReleasedMemory(
        Endo3RReleasedMemory.Params(temporal_frames=1, long_term_size=4, sim_thresh=1.1, protect_additions=1)
    )
    g = torch.Generator().manual_seed(4)
    pol.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(0, g))
    attn = torch.zeros(1, 1, pol.num_tokens)
    attn[0, 0, -4:] = 0.25  # every read goes to frame 0's spatial tokens
    pol.on_read(attn)
    pol.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(1, g))
    assert pol.added_at.tolist() == [1] * 4  # the newest addition is protected, whatever frame 0's usage


# ---- endo3r: buffers and admission ---------------------------------------------------------------------------------
def test_endo3r_similarity_compares_with_the_last_sim_window_admitted_frames_only():
    pol = build_policy("endo3r", {"temporal_frames": 1, "uncertainty_check": False, "sim_window": 1, "sim_thresh": 0.9})
    g = torch.Generator().manual_seed(5)
    a = torch.randn(1, 4, 8, generator=g)
    keys = [a, torch.randn(1, 4, 8, generator=g), a.clone(), torch.randn(1, 4, 8, generator=g)]
    for t, key in enumerate(keys):
        pol.write(key, key, _tiny_frame(t, g))
    # frame 2 repeats frame 0, but with a window of 1 it is compared with frame 1 only: admitted
    assert sorted(set(pol.frame_of.tolist())) == [0, 1, 2]


def test_endo3r_holds_at_most_one_unchecked_frame_beyond_the_fifo_without_observe():
    pol = build_policy("endo3r", {"temporal_frames": 2, "spatial_capacity": 4, "sim_thresh": 1.1})
    g = torch.Generator().manual_seed(6)
    for t in range(6):  # the check is on but no pose ever arrives
        pol.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(t, g))
        assert len(pol.temporal) <= 3 and pol.num_tokens <= pol.capacity == 4 + 3 * 4
    assert len(pol.temporal) == 3 and pol.num_spatial_tokens == 4


def test_endo3r_spatial_capacity_0_is_a_temporal_only_memory():
    pol = build_policy("endo3r", {"temporal_frames": 2, "spatial_capacity": 0, "uncertainty_check": False})
    g = torch.Generator().manual_seed(7)
    for t in range(5):
        pol.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(t, g))
    keys, _, _, mask = pol._tokens()
    assert pol.num_spatial_tokens == 0 and keys.shape == (1, 8, 8) and mask is None
    assert pol.read(torch.randn(1, 4, 8), _reader).shape == (1, 4, 8)


def test_endo3r_without_the_check_never_computes_flow():
    calls = []

    def flow_fn(a, b):
        calls.append(1)
        return np.zeros(a.shape[:2] + (2,), np.float32)

    # 2 frames: the previous frame is still in the FIFO when the next one is observed
    pol = Endo3RMemory(Endo3RMemory.Params(temporal_frames=2, uncertainty_check=False, sim_thresh=1.1), flow_fn=flow_fn)
    g = torch.Generator().manual_seed(8)
    T0, T1 = _x_baseline()
    for t in range(4):
        fs = _tiny_frame(t, g)
        pol.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), fs)
        fs.T_wc, fs.K = T0 if t % 2 == 0 else T1, K
        pol.observe(fs)
    assert calls == [] and pol.stats["checked_tokens"] == 0 and pol.num_spatial_tokens == 8


def test_endo3r_rejects_a_flow_fn_of_the_wrong_size():
    pol = Endo3RMemory(
        Endo3RMemory.Params(temporal_frames=1, sim_thresh=1.1), flow_fn=lambda a, b: np.zeros((16, 16, 2), np.float32)
    )
    g = torch.Generator().manual_seed(9)
    with pytest.raises(ValueError, match="flow_fn returned shape"):
        for t, T in enumerate(_x_baseline()):
            fs = _tiny_frame(t, g)
            pol.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), fs)
            fs.T_wc, fs.K = T, K
            pol.observe(fs)


@pytest.mark.parametrize("name", ["endo3r", "endo3r_released"])
def test_a_key_whose_token_count_is_not_the_grids_is_rejected(name):
    pol = build_policy(name)
    with pytest.raises(ValueError, match=r"grid \(2, 2\) has 4 tokens but the key has 5"):
        pol.write(torch.randn(1, 5, 8), torch.randn(1, 5, 8), _tiny_frame(0, torch.Generator().manual_seed(10)))


def _two_frame_check(K1: torch.Tensor, flow: torch.Tensor, conf0: torch.Tensor | None = None, **params) -> Endo3RMemory:
    """Endo3R memory after frame 0 (identity pose, intrinsics K) and frame 1 (x baseline, intrinsics K1) with the
    forward flow `flow` (B, H, W, 2) given in frame 1's extras: frame 0 has been checked and admitted."""
    B = flow.shape[0]
    pol = Endo3RMemory(Endo3RMemory.Params(temporal_frames=1, sim_thresh=1.1, **params))
    g = torch.Generator().manual_seed(11)
    for t, T in enumerate(_x_baseline(batch=B)):
        conf = conf0 if t == 0 and conf0 is not None else torch.full((B, H, W), 2.0)
        fs = FrameState(t, None, torch.zeros(B, H, W, 3), conf, (H // PATCH, W // PATCH))
        pol.write(torch.randn(B, 4, 8, generator=g), torch.randn(B, 4, 8, generator=g), fs)
        fs.T_wc, fs.K = T, (K if t == 0 else K1).repeat(B, 1, 1)
        if t == 1:
            fs.extras[FLOW_EXTRA_KEY] = flow
        pol.observe(fs)
    return pol


def test_endo3r_check_uses_each_frames_own_intrinsics():
    """Frame 1's principal point is 4 px lower (a re-cropped stream): a rigid plane 50 mm away appears 4 px lower
    and 30 * 2 / 50 = 1.2 px to the left. Under the two frames' own K that flow is consistent; judged with frame 0's
    K for both it crosses the epipolar rows by 4 px (Sampson 2.8 px > 2) and every token would go."""
    K1 = K.clone()
    K1[0, 1, 2] += 4.0
    flow = torch.zeros(1, H, W, 2, dtype=torch.float64)
    flow[..., 0], flow[..., 1] = -1.2, 4.0
    pol = _two_frame_check(K1, flow)
    assert pol.stats["checked_tokens"] == 4 and pol.stats["removed_tokens"] == 0
    assert _two_frame_check(K, flow).stats["removed_tokens"] == 4  # positive control: same flow, unchanged K


def test_endo3r_prunes_slots_by_their_best_live_confidence_across_the_batch():
    # token: 0 alive in item 0 at conf 1.5, removed for item 1 (where its conf is 10); 1: conf 1.5 / 5; 2: 3 / 3;
    # 3: 4 / 4. A slot ranks by the highest conf among the items still using it: 1.5, 5, 3, 4 -> tokens 1 and 3 stay
    conf = torch.empty(2, H, W)
    for tok, (c0, c1) in enumerate([(1.5, 10.0), (1.5, 5.0), (3.0, 3.0), (4.0, 4.0)]):
        r, c = divmod(tok, 2)
        conf[0, r * 16 : r * 16 + 16, c * 16 : c * 16 + 16] = c0
        conf[1, r * 16 : r * 16 + 16, c * 16 : c * 16 + 16] = c1
    flow = torch.zeros(2, H, W, 2, dtype=torch.float64)
    flow[1, :16, :16, 1] = 8.0  # item 1, token 0: across its epipolar row
    pol = _two_frame_check(K, flow, conf0=conf, spatial_capacity=2)
    assert pol.stats["removed_tokens"] == 1
    assert pol.token_of.tolist() == [1, 3] and pol.alive.all()


# ---- Sampson rules: boundaries -----------------------------------------------------------------------------------
def test_pixel_sampson_matches_targets_within_half_a_pixel_of_the_image():
    # 32 x 48 (not square): a target is inside when u in [-0.5, W - 0.5] and v in [-0.5, H - 0.5]
    h, w = 32, 48
    flow = torch.zeros(1, h, w, 2, dtype=torch.float64)
    expected = torch.ones(1, h, w, dtype=torch.bool)
    cases = [  # (v, u, flow, matched)
        (0, 0, (-0.4, 0.0), True),
        (0, 1, (-1.6, 0.0), False),
        (0, 47, (0.4, 0.0), True),
        (0, 46, (1.6, 0.0), False),
        (31, 0, (0.0, 0.4), True),
        (31, 1, (0.0, 0.6), False),  # v = 31.6 > H - 0.5, although < W - 0.5
        (30, 5, (0.0, -30.4), True),
        (30, 6, (0.0, -30.6), False),
    ]
    for v, u, f, m in cases:
        flow[0, v, u] = torch.tensor(f, dtype=torch.float64)
        expected[0, v, u] = m
    valid = torch.ones(1, h, w, dtype=torch.bool)
    valid[0, 10, 10] = False  # untrusted flow: never matched
    expected[0, 10, 10] = False
    T0, T1 = _x_baseline()
    _, matched = pixel_sampson(flow, T0, T1, K, valid=valid)
    assert torch.equal(matched, expected)


def test_fixed_rule_judges_a_token_with_exactly_min_matched_of_its_pixels():
    T0, T1 = _x_baseline()
    flow = torch.zeros(1, H, W, 2, dtype=torch.float64)
    flow[0, 16:, 16:, 0] = 200.0  # token 3 leaves the image ...
    flow[0, 16:20, 16:] = torch.tensor([0.0, 9.0], dtype=torch.float64)  # ... but 4 of its 16 rows: 64 / 256 = 25 %
    removed = sampson_token_mask(flow, T0, T1, K, patch=PATCH, thresh_px=2.0, min_matched=0.25)
    assert removed[0].tolist() == [False, False, False, True]


def test_fixed_rule_removes_only_tokens_strictly_over_beta():
    T0, T1 = _x_baseline()
    flow = torch.zeros(1, H, W, 2, dtype=torch.float64)
    flow[0, 16:, 16:, 1] = 9.0
    dist, _ = token_sampson(flow, T0, T1, K, patch=PATCH)
    beta = float(dist[0, 3])
    assert beta == pytest.approx(9 / math.sqrt(2))  # a vertical shift across a row epipolar line: d = dy / sqrt(2)
    assert not sampson_token_mask(flow, T0, T1, K, patch=PATCH, thresh_px=beta).any()
    below = float(np.nextafter(beta, 0.0))
    assert sampson_token_mask(flow, T0, T1, K, patch=PATCH, thresh_px=below)[0].tolist() == [False] * 3 + [True]


@pytest.mark.parametrize("rule", ["mean_3sigma", "median"])
def test_adaptive_rules_flag_nothing_when_every_distance_is_zero(rule):
    # no baseline: F = 0 and every Sampson distance is 0 by definition; a pixel is flagged only *over* the threshold
    T0, _ = _x_baseline()
    flow = torch.zeros(1, H, W, 2, dtype=torch.float64)
    flow[0, :16, :, 1] = 5.0
    assert not sampson_token_mask(flow, T0, T0, K, patch=PATCH, rule=rule).any()


def test_adaptive_rule_removes_a_token_only_when_more_than_token_frac_is_flagged():
    T0, T1 = _x_baseline()
    flow = torch.zeros(1, H, W, 2, dtype=torch.float64)
    flow[0, 16:24, 16:, 1] = -9.0  # token 3: exactly half of its pixels 6.4 px off their row (targets inside)
    flow[0, :12, 16:, 1] = 9.0  # token 1: three quarters
    # the median is 0 (most pixels are exact), so the floor of 1 px is the threshold
    removed = sampson_token_mask(flow, T0, T1, K, patch=PATCH, rule="median", floor_px=1.0, token_frac=0.5)
    assert removed[0].tolist() == [False, True, False, False]


def test_adaptive_rule_keeps_a_token_with_too_few_matched_pixels_unjudged():
    T0, T1 = _x_baseline()
    flow = torch.zeros(1, H, W, 2, dtype=torch.float64)
    flow[0, :16, :16, 0] = 200.0  # token 0: its matches leave the image ...
    flow[0, 3, :10] = torch.tensor([0.0, 9.0], dtype=torch.float64)  # ... but for 10 pixels (4 %), all off their row
    flow[0, 16:, 16:, 1] = 9.0  # token 3: every pixel off its row
    removed = sampson_token_mask(flow, T0, T1, K, patch=PATCH, rule="median", floor_px=1.0, min_matched=0.25)
    assert removed[0].tolist() == [False, False, False, True]


# ---- pooling and the released uncertainty --------------------------------------------------------------------------
def test_pool_tokens_rejects_a_size_not_a_multiple_of_the_patch_in_either_dimension():
    with pytest.raises(ValueError, match="not a multiple"):
        pool_tokens(torch.zeros(1, 32, 40), 16)
    with pytest.raises(ValueError, match="not a multiple"):
        pool_tokens(torch.zeros(1, 40, 32), 16)


def test_pool_tokens_ignores_unweighted_nan_and_marks_empty_tokens_nan():
    x = torch.ones(1, 32, 32, dtype=torch.float64)
    x[0, 0, 0] = float("nan")  # an unmatched pixel's meaningless value
    weight = torch.ones(1, 32, 32)
    weight[0, 0, 0] = 0
    weight[0, 16:, 16:] = 0  # token 3: no weighted pixel at all
    mean, frac = pool_tokens(x, 16, weight)
    assert mean[0, :3].tolist() == [1.0, 1.0, 1.0] and math.isnan(float(mean[0, 3]))
    assert frac[0].tolist() == [255 / 256, 1.0, 1.0, 0.0]


def test_uncertainty_3d_distance_analytic():
    """Reference pointmap X_ref(v, u) = (u, 10 v, 0); the current one is X_ref at p + flow(p) lifted by
    z(p) = 1 + u + 10 v, so d(p) = z(p): u = (z - 1) / 34 over inside pixels, kept where |flow| > its mean."""
    h, w = 4, 6  # not square
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    flow = torch.zeros(1, h, w, 2)
    flow[0, :, :3, 0] = 1.0  # left half moves one pixel right
    flow[0, 3, 5, 0] = 5.0  # its target (u = 10) is outside the image: uncertainty 0
    ref = torch.stack([u, 10 * v, torch.zeros_like(u)], -1)[None]
    tu, tv = u + flow[0, ..., 0], v + flow[0, ..., 1]
    z = 1 + u + 10 * v
    cur = torch.stack([tu, 10 * tv, z], -1)[None]
    cur[0, 3, 5] = torch.tensor([0.0, 0.0, 100.0])  # outside: must not enter the normalisation
    mag = flow[0].norm(dim=-1)
    expected = (z - 1) / 34 * (mag > mag.mean())
    expected[3, 5] = 0.0
    torch.testing.assert_close(uncertainty_3d_distance(flow, cur, ref)[0], expected, rtol=0, atol=1e-5)


def test_released_uncertainty_flows_the_current_frame_to_the_last_spatial_frame():
    """Frame 1 is frame 0's pointmap seen through the flow (left half: 1 px right) with token 0 lifted 5 mm: its
    uncertainty is 1 (the maximum), every other token's 0 (exact, or masked by the small-flow rule)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    flow = torch.zeros(H, W, 2)
    flow[:, :16, 0] = 1.0
    calls = []

    def flow_fn(a, b):
        calls.append((int(a[0, 0, 0]), int(b[0, 0, 0])))
        return flow.numpy()

    pts0 = torch.stack([u, 10 * v, torch.zeros_like(u)], -1)[None]
    lift = torch.zeros(H, W)
    lift[:16, :16] = 5.0
    pts1 = torch.stack([u + flow[..., 0], 10 * v, lift], -1)[None]
    pol = Endo3RReleasedMemory(Endo3RReleasedMemory.Params(temporal_frames=1, sim_thresh=1.1), flow_fn=flow_fn)
    g = torch.Generator().manual_seed(12)
    for t, (value, pts) in enumerate([(0, pts0), (255, pts1)]):
        image = torch.full((1, H, W, 3), value, dtype=torch.uint8)
        fs = FrameState(t, image, pts, torch.full((1, H, W), 2.0), (2, 2))
        pol.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), fs)
    assert calls == [(255, 0)]  # current image first, as released
    torch.testing.assert_close(pol.u, torch.tensor([[0.0] * 4 + [1.0, 0.0, 0.0, 0.0]]), rtol=0, atol=1e-4)


def test_released_logit_weight_is_exp_of_minus_gain_times_uncertainty():
    pol = Endo3RReleasedMemory(Endo3RReleasedMemory.Params(temporal_frames=1, sim_thresh=1.1))
    g = torch.Generator().manual_seed(13)
    pol.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(0, g))
    pol.u[:] = torch.tensor([[0.0, 0.025, 0.05, 0.5]])
    _, _, w, _ = pol._tokens()
    expected = torch.tensor([1.0, math.exp(-0.5), math.exp(-1.0), 0.1])  # gain 20; the last clamped at weight_min
    torch.testing.assert_close(w[0, -4:], expected)
    assert torch.equal(w[0, :4], torch.ones(4))  # the temporal frame is not weighted


def test_released_with_temporal_frames_0_reads_the_spatial_buffer_only():
    pol = build_policy("endo3r_released", {"temporal_frames": 0, "sim_thresh": 1.1, "long_term_size": 8})
    g = torch.Generator().manual_seed(14)
    for t in range(3):
        pol.write(torch.randn(1, 4, 8, generator=g), torch.randn(1, 4, 8, generator=g), _tiny_frame(t, g))
    keys, _, _, _ = pol._tokens()
    assert pol.num_tokens == pol.capacity == 8 and keys.shape == (1, 8, 8)
