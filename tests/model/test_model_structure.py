"""State-dict layout against the public checkpoints' reference dumps, and the RoPE analytic properties."""

import ast
import math
import re
from pathlib import Path

import pytest
import torch

from endo3r.model import Endo3R, ModelConfig, load_model_config
from endo3r.model.rope import apply_rope2d, token_positions

REF = Path(__file__).resolve().parents[1] / "fixtures" / "reference"


def _read_tsv(name: str) -> list[tuple[str, tuple]]:
    rows = [line.split("\t") for line in (REF / name).read_text().splitlines() if line]
    return [(k, ast.literal_eval(shape)) for k, shape, _ in rows]


@pytest.fixture(scope="module")
def full_model():
    with torch.device("meta"):  # no memory, no init cost
        return Endo3R(ModelConfig.full())


def _compare(sd: dict, ref: list[tuple[str, tuple]]) -> None:
    got = [(k, tuple(v.shape)) for k, v in sd.items()]
    assert len(got) == len(ref)
    for i, (g, r) in enumerate(zip(got, ref)):
        assert g == r, f"entry {i}: model {g} != reference {r}"


def test_full_state_dict_equals_spann3r_reference(full_model):
    ref = _read_tsv("spann3r_state_dict.tsv")
    assert len(ref) == 1101
    _compare(full_model.state_dict(), ref)


def test_backbone_state_dict_equals_dust3r_512_dpt_reference(full_model):
    ref = _read_tsv("dust3r_vitl_dpt512_state_dict.tsv")
    assert len(ref) == 1009
    _compare(full_model.dust3r.state_dict(), ref)


def test_dpt_scratch_aliases_share_tensors():
    m = Endo3R(ModelConfig.tiny())
    scratch = m.dust3r.downstream_head1.dpt.scratch
    for i in range(4):
        assert getattr(scratch, f"layer{i + 1}_rn").weight is scratch.layer_rn[i].weight


def test_yaml_configs_match_presets():
    assert load_model_config("full") == ModelConfig.full()
    assert load_model_config("tiny") == ModelConfig.tiny()
    assert load_model_config("tiny", ["enc_depth=3"]).enc_depth == 3
    with pytest.raises(ValueError, match="enc_dept"):
        load_model_config("tiny", ["enc_dept=3"])
    with pytest.raises(ValueError, match="img_size"):
        ModelConfig(img_size=[60, 80])


def test_tiny_has_the_same_names_as_full(full_model):
    tiny = Endo3R(ModelConfig.tiny())

    # Same classes: only the block counts differ, so names agree after dropping the per-block index.
    def norm(k):
        return re.sub(r"(enc_blocks|dec_blocks2?|value_encoder)\.\d+\.", r"\1.*.", k)

    assert sorted({norm(k) for k in tiny.state_dict()}) == sorted({norm(k) for k in full_model.state_dict()})


# ---- RoPE 2D --------------------------------------------------------------------------------------------------
def test_rope_matches_explicit_rotation():
    d = 16  # head dim: channels 0..7 use the row, 8..15 the column; inside each half i pairs with i + 4
    x = torch.randn(1, 1, 1, d, dtype=torch.float64)
    y_pos, x_pos = 3, 5
    out = apply_rope2d(x, torch.tensor([[[y_pos, x_pos]]]), base=100.0)
    for half, p in ((0, y_pos), (8, x_pos)):
        for i in range(4):
            theta = p * 100.0 ** (-i / 4)
            a, b = x[..., half + i], x[..., half + i + 4]
            torch.testing.assert_close(out[..., half + i], a * math.cos(theta) - b * math.sin(theta))
            torch.testing.assert_close(out[..., half + i + 4], b * math.cos(theta) + a * math.sin(theta))


def test_rope_preserves_norms_and_depends_only_on_relative_position():
    torch.manual_seed(0)
    q = torch.randn(2, 3, 1, 64, dtype=torch.float64)
    k = torch.randn(2, 3, 1, 64, dtype=torch.float64)

    def score(pq, pk):
        rq = apply_rope2d(q, torch.tensor(pq).expand(2, 1, 2))
        rk = apply_rope2d(k, torch.tensor(pk).expand(2, 1, 2))
        torch.testing.assert_close(rq.norm(dim=-1), q.norm(dim=-1))
        return (rq * rk).sum(-1)

    base = score([[2, 7]], [[5, 1]])
    shifted = score([[2 + 11, 7 - 4]], [[5 + 11, 1 - 4]])
    torch.testing.assert_close(base, shifted)
    assert not torch.allclose(base, score([[2, 7]], [[6, 1]]))  # a different offset changes it


def test_token_positions_row_major():
    pos = token_positions(2, 3)
    assert pos[0].tolist() == [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]
