"""`export_weights(..., model=X)` records X only when the file's weights fill X's whole network: a config deeper
than the weights (enc_depth 3 for a 2-block file) fits every tensor the file has, and recording it would have
`reconstruct` run a network with randomly initialised blocks."""

from __future__ import annotations

import torch

from endo3r.export.checkpoint import export_weights
from endo3r.export.checkpoint import main as export_main
from endo3r.model.config import load_model_config
from endo3r.model.endo3r import Endo3R
from endo3r.paths import configs_dir


def _released(tmp_path, drop=lambda k: False):
    """A weights-only tiny file (the released layout, no config), without the names `drop` picks."""
    torch.manual_seed(0)
    sd = {k: v for k, v in Endo3R(load_model_config("tiny")).state_dict().items() if not drop(k)}
    src = tmp_path / "released.pth"
    torch.save({"model": sd}, src)
    return src


def test_a_config_deeper_than_the_weights_is_refused_naming_the_missing_parameters(tmp_path, capsys):
    src = _released(tmp_path)
    deep = tmp_path / "tiny_deep.yaml"
    deep.write_text((configs_dir() / "model" / "tiny.yaml").read_text().replace("enc_depth: 2", "enc_depth: 3"))
    out = tmp_path / "mislabel.pth"
    assert export_main([str(src), str(out), "--model", str(deep)]) == 2
    err = capsys.readouterr().err
    assert f"do not fill model={deep}" in err and "dust3r.enc_blocks.2." in err, err
    assert not out.exists()


def test_a_dpt_alias_absent_from_the_file_is_not_a_missing_parameter(tmp_path):
    # layer1_rn and layer_rn.0 are one tensor under two names: a file holding either fills it
    src = _released(tmp_path, drop=lambda k: ".layer1_rn." in k)
    out = export_weights(src, tmp_path / "ok.pth", model="tiny")
    want = {**load_model_config("tiny").to_dict(), "principal_point": "half_size"}  # a config-less file's
    assert torch.load(out, weights_only=True)["model_config"] == want
