"""Memory read-out, the policy interface and registry, and the spann3r bound over a 500-frame tiny stream."""

import pytest
import torch

from endo3r.model import POLICIES, Endo3R, FrameState, MemoryPolicy, ModelConfig, build_policy, register_policy
from endo3r.model.memory import memory_attention


def _frame(i, b=1, grid=(2, 3)):
    return FrameState(index=i, image=None, pts3d_world=torch.zeros(b, 32, 48, 3), conf=torch.ones(b, 32, 48), grid=grid)


def test_memory_attention_threshold_and_residual():
    torch.manual_seed(0)
    ident = lambda x: x  # noqa: E731 - norms replaced so the expected value is computable by hand
    q, k, v = torch.randn(1, 2, 4), torch.randn(1, 5, 4), torch.randn(1, 5, 4)
    out, attn = memory_attention(q, k, v, ident, ident, ident, attn_thresh=0.15)
    w = (q @ k.transpose(1, 2) / 2.0).softmax(-1)
    w = torch.where(w < 0.15, 0.0, w)
    w = w / w.sum(-1, keepdim=True)
    torch.testing.assert_close(attn, w)
    torch.testing.assert_close(out, w @ v + q)
    torch.testing.assert_close(attn.sum(-1), torch.ones(1, 2))
    # a masked slot gets no weight
    _, attn_m = memory_attention(q, k, v, ident, ident, ident, key_mask=torch.tensor([[True] * 4 + [False]]))
    assert torch.all(attn_m[..., 4] == 0)


def test_registry_and_params():
    assert {"spann3r", "append_all"} <= set(POLICIES)
    with pytest.raises(ValueError, match="registered"):
        build_policy("nope")
    with pytest.raises(ValueError, match="long_mem_siz.*valid"):
        build_policy("spann3r", {"long_mem_siz": 3})

    @register_policy("_test_fifo")
    class Fifo(MemoryPolicy):
        def reset(self):
            self.k = None

        def write(self, key, value, frame):
            self.k, self.v = key, value

        def _tokens(self):
            return self.k, self.v, None, None

        @property
        def num_tokens(self):
            return 0 if self.k is None else self.k.shape[1]

    try:
        assert isinstance(build_policy("_test_fifo"), Fifo)
        with pytest.raises(ValueError, match="already registered"):
            register_policy("_test_fifo")(type("Other", (MemoryPolicy,), {}))
    finally:
        POLICIES.pop("_test_fifo")


def test_append_all_keeps_everything_until_its_guard():
    pol = build_policy("append_all", {"max_tokens": 12})
    for i in range(2):
        pol.write(torch.randn(1, 6, 8), torch.randn(1, 6, 8), _frame(i))
    assert pol.num_tokens == 12
    with pytest.raises(ValueError, match="max_tokens=12"):
        pol.write(torch.randn(1, 6, 8), torch.randn(1, 6, 8), _frame(2))


def test_spann3r_skips_redundant_frames_and_prunes_by_usage():
    pol = build_policy("spann3r", {"long_mem_size": 12, "work_mem_frames": 2, "sim_thresh": 0.95})
    key = torch.randn(1, 6, 8)
    pol.write(key, key, _frame(0))
    pol.write(key * 2, key, _frame(1))  # cosine 1 with frame 0: skipped
    assert pol.num_tokens == 6
    for i in range(2, 12):
        pol.write(torch.randn(1, 6, 8), torch.randn(1, 6, 8), _frame(i))
        assert pol.num_tokens <= pol.capacity == 12 + 2 * 6
    # pruning keeps the working frame and the long-term tokens with the highest mean attention per read
    pol = build_policy("spann3r", {"long_mem_size": 9, "work_mem_frames": 1, "sim_thresh": 2.0, "protect_frames": 1})
    frames = [torch.randn(1, 6, 8) for _ in range(3)]
    pol.write(frames[0], frames[0], _frame(0))
    pol.on_read(torch.tensor([[[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]]]))
    pol.write(frames[1], frames[1], _frame(1))
    attn = torch.zeros(1, 1, 12)
    attn[0, 0, [3, 6, 7]] = 0.5  # token 3: 1.5 over 2 reads; frame-1 tokens 0, 1: 0.5 over 1 read
    pol.on_read(attn)
    pol.write(frames[2], frames[2], _frame(2))
    expected = torch.cat([frames[0][:, [3]], frames[1][:, [0, 1]], frames[2]], dim=1)
    torch.testing.assert_close(pol.keys, expected)


@pytest.mark.parametrize("n_frames", [80, pytest.param(500, marks=pytest.mark.slow)])
def test_spann3r_capacity_never_exceeded_over_tiny_stream(n_frames):
    torch.manual_seed(0)
    model = Endo3R(ModelConfig.tiny()).eval()
    # 32x48 keeps 500 frames fast; sim_thresh > 1 writes every frame so pruning is exercised every step.
    pol = build_policy("spann3r", {"long_mem_size": 40, "work_mem_frames": 3, "sim_thresh": 1.5})
    state = model.init_stream(pol)
    sizes = []
    with torch.no_grad():
        for _ in range(n_frames):
            model.stream_step(state, torch.rand(1, 3, 32, 48) * 2 - 1)
            sizes.append(pol.num_tokens)
            assert pol.num_tokens <= 40 + 3 * 6
    assert pol.capacity == 40 + 3 * 6
    assert max(sizes[40:]) == max(sizes) and sizes[-1] >= 40  # it fills, then stays bounded


def test_spann3r_protects_the_last_work_plus_5_writes_from_pruning():
    # Spann3R keeps the tokens of the last work_mem_frames + 5 writes whatever their usage: a frame that just left
    # the working memory has had too few reads to be judged. Frame 0 is the most attended; frames 1..7 never are.
    work, n = 1, 4
    pol = build_policy("spann3r", {"long_mem_size": 6 * n, "work_mem_frames": work, "sim_thresh": 2.0})
    g = torch.Generator().manual_seed(5)
    for i in range(8):
        pol.write(torch.randn(1, n, 8, generator=g), torch.randn(1, n, 8, generator=g), _frame(i))
        attn = torch.zeros(1, 1, pol.num_tokens)
        attn[0, 0, :n] = 1.0 / n  # every read goes to frame 0's tokens
        pol.on_read(attn)
        assert pol.num_tokens <= pol.capacity
    # after the 8th write 28 long-term tokens > 24: cut to 24 = the last 6 writes, frame 0 out despite its usage
    assert sorted(set(pol.frame_of.tolist())) == [2, 3, 4, 5, 6, 7]
    params = {"long_mem_size": 6 * n, "work_mem_frames": work, "sim_thresh": 2.0, "protect_frames": 1}
    pol = build_policy("spann3r", params)
    for i in range(8):
        pol.write(torch.randn(1, n, 8, generator=g), torch.randn(1, n, 8, generator=g), _frame(i))
        attn = torch.zeros(1, 1, pol.num_tokens)
        attn[0, 0, :n] = 1.0 / n
        pol.on_read(attn)
    assert 0 in pol.frame_of.tolist()  # without the protection, usage keeps frame 0
