"""RoPE under torch.compile: no graph break from the table cache, compiled outputs equal the eager ones.

The eager path caches the cos/sin tables by the positions' storage (`data_ptr`), which dynamo cannot trace: it
breaks the graph at every attention layer, and under CUDA graphs the cached tables would be graph outputs that the
next replay overwrites. While compiling, `_rope_tables` computes the tables inline instead.
"""

from pathlib import Path

import pytest
import torch
import torch._dynamo as dynamo

import endo3r.model.rope as rope
from endo3r.model import Endo3R, ModelConfig, build_policy

ROPE_FILE = Path(rope.__file__).name


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return Endo3R(ModelConfig.tiny()).eval()


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    dynamo.reset()
    yield
    dynamo.reset()


def _breaks_in_rope(explained) -> list[str]:
    """Graph-break reasons whose user stack passes through rope.py."""
    hits = []
    for br in explained.break_reasons:
        frames = [f"{fr.filename}:{fr.lineno}" for fr in (br.user_stack or [])]
        if any(Path(f.rsplit(":", 1)[0]).name == ROPE_FILE for f in frames) or ROPE_FILE in str(br.reason):
            hits.append(f"{br.reason} at {frames[-1] if frames else '?'}")
    return hits


def test_compiling_tables_equal_cached_tables_bitwise(monkeypatch):
    # The inline (compiling) path must give exactly the eager cache's tables, so compiled and eager runs agree.
    pos = rope.token_positions(4, 5)
    for dtype in (torch.float32, torch.bfloat16):
        rope._tables.clear()
        cached = rope._rope_tables(pos, 16, 100.0, dtype)
        assert len(rope._tables) == 1
        monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
        inline = rope._rope_tables(pos, 16, 100.0, dtype)
        monkeypatch.undo()
        assert len(rope._tables) == 1  # the compiling path neither reads nor fills the cache
        for a, b in zip(cached, inline, strict=True):
            assert a.dtype == dtype and torch.equal(a, b)


def test_encode_and_decode_trace_without_a_graph_break_from_rope(tiny):
    torch.set_num_threads(1)
    img = torch.rand(1, 3, 64, 80) * 2 - 1
    with torch.no_grad():
        feat, pos = tiny.dust3r.encode(img)
        ex_enc = dynamo.explain(tiny.dust3r.encode)(img)
        ex_dec = dynamo.explain(tiny.dust3r.decode)(feat, pos, feat.clone(), pos.clone())
    assert _breaks_in_rope(ex_enc) == [] and _breaks_in_rope(ex_dec) == []
    # The whole encoder and decoder are then single graphs: one break anywhere costs a CUDA-graph split.
    assert ex_enc.graph_break_count == 0 and ex_enc.graph_count == 1
    assert ex_dec.graph_break_count == 0 and ex_dec.graph_count == 1


def test_aot_eager_compiled_stream_equals_eager(tiny):
    # The fixed-shape parts compiled as `Endo3R.compile_static` compiles them (dynamic=False), with the aot_eager
    # backend (dynamo + AOT autograd tracing, no inductor codegen: seconds on a CPU), over a 4-frame stream.
    torch.set_num_threads(1)
    comp = Endo3R(ModelConfig.tiny()).eval()
    comp.load_state_dict(tiny.state_dict())
    for name in ("encode", "decode", "head"):
        setattr(comp.dust3r, name, torch.compile(getattr(comp.dust3r, name), backend="aot_eager", dynamic=False))
    comp.encode_value = torch.compile(comp.encode_value, backend="aot_eager", dynamic=False)
    imgs = torch.rand(1, 4, 3, 64, 80, generator=torch.Generator().manual_seed(3)) * 2 - 1
    rope._tables.clear()
    with torch.no_grad():
        got = comp(imgs, build_policy("spann3r"))
        assert len(rope._tables) == 0  # no eager fallback ran the cached path inside the compiled parts
        want = tiny(imgs, build_policy("spann3r"))
    torch.testing.assert_close(got["pts3d_world"], want["pts3d_world"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got["conf"], want["conf"], rtol=1e-4, atol=1e-5)
