"""The checkpoint loader on random-weight tiny models saved in each public layout."""

import argparse
from pathlib import Path

import pytest
import torch

from endo3r.model import DUSt3R, Endo3R, ModelConfig, load_checkpoint

MEMORY_MODULES = ("value_encoder.", "value_norm.", "value_out.", "pos_patch_embed.", "norm_", "attn_head_")


class Opaque:
    """An object outside torch's weights-only allow-list."""


def _model(seed: int) -> Endo3R:
    torch.manual_seed(seed)
    return Endo3R(ModelConfig.tiny())


def _assert_same(a: dict, b: dict, keys) -> None:
    for k in keys:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


def test_spann3r_layout_loads_everything(tmp_path):
    src, dst = _model(0), _model(1)
    path = tmp_path / "spann3r.pth"
    torch.save({"model": src.state_dict(), "epoch": 3}, path)
    rep = load_checkpoint(dst, path)
    assert rep.layout == "spann3r"
    assert rep.missing == [] and rep.unexpected == [] and rep.mismatched == []
    _assert_same(dst.state_dict(), src.state_dict(), src.state_dict())


def test_legacy_pickle_format_is_read_whole_and_loaded_weights_do_not_stay_mapped(tmp_path):
    # Zip-format files are memory-mapped; files from before torch 1.6's zip format cannot be and are read whole.
    src, dst = _model(0), _model(1)
    path = tmp_path / "legacy.pth"
    torch.save({"model": src.state_dict()}, path, _use_new_zipfile_serialization=False)
    assert load_checkpoint(dst, path).missing == []
    _assert_same(dst.state_dict(), src.state_dict(), src.state_dict())
    mapped = tmp_path / "zip.pth"
    torch.save({"model": src.state_dict()}, mapped)
    fresh = _model(2)
    load_checkpoint(fresh, mapped)
    mapped.unlink()  # the model owns copies: deleting the file must not touch its weights
    _assert_same(fresh.state_dict(), src.state_dict(), src.state_dict())


def test_dust3r_layout_with_namespace_initialises_backbone_and_value_patch_embed(tmp_path):
    src, dst = _model(0), _model(1)
    path = tmp_path / "DUSt3R_tiny_dpt.pth"
    args = argparse.Namespace(model="AsymmetricCroCo3DStereo(pos_embed='RoPE100', head_type='dpt')")
    torch.save({"model": src.dust3r.state_dict(), "args": args}, path)
    rep = load_checkpoint(dst, path)  # weights_only with the Namespace allow-listed, no trust needed
    assert rep.layout == "dust3r" and rep.args == args.model
    assert not [k for k in rep.missing if k.startswith("dust3r.")]
    assert rep.unexpected == [] and rep.mismatched == []
    assert all(k.startswith(MEMORY_MODULES) for k in rep.missing)
    got = dst.state_dict()
    _assert_same(
        {k[7:]: v for k, v in got.items() if k.startswith("dust3r.")}, src.dust3r.state_dict(), src.dust3r.state_dict()
    )
    torch.testing.assert_close(got["pos_patch_embed.proj.weight"], src.dust3r.patch_embed.proj.weight)
    assert rep.initialised["pos_patch_embed.proj.bias"] == "patch_embed.proj.bias"  # the file's name
    assert "pos_patch_embed.proj.weight" not in rep.missing


def test_croco_file_without_second_decoder_copies_the_first(tmp_path):
    src, dst = _model(0), _model(1)
    sd = {k: v for k, v in src.dust3r.state_dict().items() if not k.startswith("dec_blocks2.")}
    torch.save({"model": sd}, tmp_path / "croco.pth")
    load_checkpoint(dst, tmp_path / "croco.pth")
    torch.testing.assert_close(dst.dust3r.dec_blocks2[1].mlp.fc1.weight, src.dust3r.dec_blocks[1].mlp.fc1.weight)


def test_plain_state_dict_safetensors_and_bare_backbone(tmp_path):
    pytest.importorskip("safetensors")
    from safetensors.torch import save_file

    src = _model(0)
    sd = {k: v.clone().contiguous() for k, v in src.state_dict().items()}
    # safetensors refuses shared storage: drop the layer{i}_rn aliases, loading layer_rn.{i} sets both names.
    sd = {k: v for k, v in sd.items() if not k.split(".")[-2].startswith("layer") or "layer_rn" in k}
    save_file(sd, tmp_path / "m.safetensors")
    dst = _model(1)
    rep = load_checkpoint(dst, tmp_path / "m.safetensors")
    assert rep.missing == [] and rep.unexpected == []
    torch.testing.assert_close(
        dst.dust3r.downstream_head2.dpt.scratch.layer3_rn.weight,
        src.dust3r.downstream_head2.dpt.scratch.layer3_rn.weight,
    )
    # a Spann3R file into a bare DUSt3R: the prefix is stripped, memory modules reported as unexpected
    torch.save(src.state_dict(), tmp_path / "plain.pth")
    bare = DUSt3R(ModelConfig.tiny())
    rep = load_checkpoint(bare, tmp_path / "plain.pth")
    assert rep.missing == [] and sorted(rep.unexpected) == sorted(k for k in src.state_dict() if k[:7] != "dust3r.")


def test_shape_mismatch_is_reported_not_loaded(tmp_path):
    src = _model(0)
    sd = src.state_dict()
    sd["value_out.weight"] = torch.zeros(3, 3)
    torch.save({"model": sd}, tmp_path / "bad.pth")
    dst = _model(1)
    before = dst.value_out.weight.clone()
    rep = load_checkpoint(dst, tmp_path / "bad.pth")
    assert rep.mismatched == [("value_out.weight", (3, 3), tuple(before.shape))]
    assert rep.missing == ["value_out.weight"]
    torch.testing.assert_close(dst.value_out.weight, before)


def test_missing_file_and_untrusted_pickle(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pth.*naver/dust3r"):
        load_checkpoint(_model(0), tmp_path / "nope.pth")

    torch.save({"model": _model(0).state_dict(), "extra": Opaque()}, tmp_path / "odd.pth")
    with pytest.raises(ValueError, match="trust=True"):
        load_checkpoint(_model(1), tmp_path / "odd.pth")
    rep = load_checkpoint(_model(1), tmp_path / "odd.pth", trust=True)
    assert rep.missing == []


def test_a_config_less_checkpoint_gets_the_config_its_shapes_fit(tmp_path):
    from endo3r.demo import demo_weights_path
    from endo3r.model.checkpoint import match_model_configs
    from endo3r.model.config import load_model_config
    from endo3r.options import ReconstructorOptions, load_model

    # the shipped demo weights record their config: keep only their tensors, as the released checkpoints have
    weights = torch.load(demo_weights_path(), map_location="cpu", weights_only=True)
    assert "model_config" in weights
    shipped = str(tmp_path / "released_layout.pth")
    torch.save({"model": weights["model"]}, shipped)
    # tiny160 is tiny at another image size: the same shapes fit both, and the first (tiny) is the one taken
    assert match_model_configs(shipped) == ["tiny", "tiny160"]
    model = load_model(ReconstructorOptions(ckpt=shipped), "test")
    # the structure is tiny's; the principal point that of the public files, which record none
    assert model.cfg == load_model_config("tiny", ["principal_point=half_size"])
    # an explicit config the weights do not fit is an error naming the one that fits, not silently random layers
    narrow = tmp_path / "tiny_narrow.yaml"
    tiny_yaml = Path(__file__).resolve().parents[2] / "configs" / "model" / "tiny.yaml"
    narrow.write_text(tiny_yaml.read_text().replace("dec_embed_dim: 48", "dec_embed_dim: 32"))
    with pytest.raises(
        ValueError, match=r"does not fit model=.*tiny_narrow\.yaml: \d+ tensors differ.*pass model=tiny"
    ):
        load_model(ReconstructorOptions(ckpt=shipped, model=str(narrow)), "test")
    # weights of a shape no config has match none
    other = Endo3R(load_model_config("tiny", ["enc_embed_dim=32"]))
    path = tmp_path / "other.pth"
    torch.save({"model": other.state_dict()}, path)
    assert match_model_configs(path) == []


def _training_ckpt(path: Path, model: Endo3R) -> Path:
    """A file in the layout `make train` writes: the LightningModule's `net.` weights and its model_cfg."""
    state = {"net." + k: v for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, "hyper_parameters": {"model_cfg": model.cfg.to_dict()}, "epoch": 3}, path)
    return path


def test_export_keeps_the_model_config_and_load_model_builds_it_without_guessing(tmp_path, caplog):
    import logging

    from endo3r.export.checkpoint import main as export_main
    from endo3r.model.checkpoint import match_model_configs, read_checkpoint
    from endo3r.model.config import load_model_config
    from endo3r.options import ReconstructorOptions, load_model

    # tiny160 has tiny's shapes: without the config a loader would take tiny (the first fit) and warn
    cfg = load_model_config("tiny160")
    torch.manual_seed(0)
    trained = Endo3R(cfg)
    ckpt = _training_ckpt(tmp_path / "last.ckpt", trained)
    out = tmp_path / "mine.pth"
    assert export_main([str(ckpt), str(out)]) == 0
    data = torch.load(out, map_location="cpu", weights_only=True)  # still the released, weights-only layout
    assert set(data) == {"model", "model_config"}
    assert data["model_config"] == cfg.to_dict() and read_checkpoint(out).model_config == cfg.to_dict()
    assert match_model_configs(out) == ["tiny", "tiny160"]

    caplog.set_level(logging.INFO)
    model = load_model(ReconstructorOptions(ckpt=str(out)), "test")
    assert model.cfg == cfg
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert sum("loaded " in r.getMessage() for r in caplog.records) == 1  # the load summary, logged once
    _assert_same(model.state_dict(), trained.state_dict(), trained.state_dict())
    # an explicit model= still wins over the recorded one
    assert load_model(ReconstructorOptions(ckpt=str(out), model="tiny"), "test").cfg == load_model_config("tiny")


def test_export_of_a_file_without_config_records_the_named_one_or_refuses_a_misfit(tmp_path, capsys):
    from endo3r.export.checkpoint import export_weights
    from endo3r.export.checkpoint import main as export_main
    from endo3r.model.checkpoint import read_checkpoint
    from endo3r.model.config import load_model_config

    src = tmp_path / "released.pth"
    torch.save({"model": _model(0).state_dict()}, src)  # the released layout: weights only
    assert read_checkpoint(src).model_config is None
    plain = export_weights(src, tmp_path / "plain.pth")
    assert set(torch.load(plain, weights_only=True)) == {"model"}
    named = export_weights(src, tmp_path / "named.pth", model="tiny160")
    # the structure is the named one; the principal point stays that of a file recording none
    want = {**load_model_config("tiny160").to_dict(), "principal_point": "half_size"}
    assert read_checkpoint(named).model_config == want
    assert export_main([str(src), str(tmp_path / "bad.pth"), "--model", "full"]) == 2
    err = capsys.readouterr().err
    assert "do not fit model=full" in err and "mask_token: file (1, 1, 48), model (1, 1, 768)" in err
    assert not (tmp_path / "bad.pth").exists()


def test_a_recorded_config_that_is_not_a_model_config_is_named(tmp_path):
    from endo3r.options import ReconstructorOptions, load_model

    path = tmp_path / "odd.pth"
    torch.save({"model": _model(0).state_dict(), "model_config": {"enc_widht": 64}}, path)
    with pytest.raises(ValueError, match=r"odd\.pth records a model config that is not a ModelConfig.*enc_widht"):
        load_model(ReconstructorOptions(ckpt=str(path)), "test")
