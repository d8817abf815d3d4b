"""Memory policies under bf16 keys (what autocast gives them): statistics and decisions keep fp32 accuracy."""

import pytest
import torch
import torch.nn.functional as F

from endo3r.model.memory import FrameState, Spann3RMemory
from endo3r.model.memory_endo3r import Endo3RMemory, Endo3RReleasedMemory

N, C = 320, 1024  # the full model's token count at 320x256 and key width
GRID = (16, 20)


def _frame(index: int) -> FrameState:
    return FrameState(
        index=index,
        image=None,
        pts3d_world=torch.zeros(1, 256, 320, 3),
        conf=torch.ones(1, 256, 320),
        grid=GRID,
    )


def _pair(noise: float):
    """Two bf16 key sets and the exact mean cosine similarity of those bf16 values (float64)."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(1, N, C, generator=g)
    b = a + noise * torch.randn(1, N, C, generator=g)
    a, b = a.bfloat16(), b.bfloat16()
    exact = (F.normalize(a.double(), dim=-1) * F.normalize(b.double(), dim=-1)).sum(-1).mean().item()
    return a, b, exact


@pytest.mark.parametrize("cls", [Spann3RMemory, Endo3RReleasedMemory])
def test_usage_accumulates_exactly_with_bf16_keys(cls):
    policy = cls(cls.Params(sim_thresh=2.0))
    key = torch.randn(1, N, C).bfloat16()
    policy.write(key, key, _frame(0))
    reads = 2000
    attn = torch.full((1, N, N), 1.0 / (2 * N), dtype=torch.bfloat16)  # each token gets 0.5 per read
    for _ in range(reads):
        policy.on_read(attn)
    assert policy.usage.dtype == torch.float32
    exact = reads * N * attn[0, 0, 0].double().item()  # the bf16 weight is not exactly 1/640
    torch.testing.assert_close(policy.usage.double(), torch.full((1, N), exact, dtype=torch.float64), rtol=1e-4, atol=0)


@pytest.mark.parametrize("cls", [Endo3RMemory, Endo3RReleasedMemory, Spann3RMemory])
def test_similarity_check_decides_at_fp32_accuracy_on_bf16_keys(cls):
    a, b, exact = _pair(0.4)  # exact ~0.928: bf16 arithmetic is ~1e-3 off, one bf16 step is 4e-3
    for thresh, admitted in ((exact + 2e-4, True), (exact - 2e-4, False)):
        extra = {"uncertainty_check": False, "temporal_frames": 1} if cls is Endo3RMemory else {}
        policy = cls(cls.Params(sim_thresh=thresh, **extra))
        for i, key in enumerate((a, b, a.clone())):  # Endo3RMemory admits a frame when it leaves the FIFO
            policy.write(key, key, _frame(i))
        stored = policy.num_spatial_tokens if cls is Endo3RMemory else policy.keys.shape[1]
        # the third frame repeats the first (similarity 1), so only b's admission is in question
        assert stored == (2 * N if admitted else N), (cls.__name__, thresh, exact)


def test_newest_protected_frames_win_when_they_alone_exceed_the_capacity():
    # Every frame is protected and they exceed the room: the newest must stay (a float32 score made them all tie).
    n = 4
    released = Endo3RReleasedMemory(
        Endo3RReleasedMemory.Params(temporal_frames=1, long_term_size=2 * n, sim_thresh=1.1, protect_additions=5)
    )
    spann3r = Spann3RMemory(Spann3RMemory.Params(long_mem_size=n, work_mem_frames=2, sim_thresh=1.1, protect_frames=5))
    g = torch.Generator().manual_seed(6)
    for i in range(4):
        frame = FrameState(
            index=i, image=None, pts3d_world=torch.zeros(1, 32, 32, 3), conf=torch.ones(1, 32, 32), grid=(2, 2)
        )
        key = torch.randn(1, n, 8, generator=g)
        released.write(key, key, frame)
        spann3r.write(key, key, frame)
    assert released.added_at.tolist() == [2] * n + [3] * n  # 16 tokens cut to the 8 of the newest 2 frames
    # spann3r: 8 long-term tokens > 4 after the 4th write: cut to max(4, 8 working) = the 2 newest frames
    assert spann3r.frame_of.tolist() == [2] * n + [3] * n
