"""A resumed run keeps the principal-point convention its checkpoint was trained with (a run recorded before
`ModelConfig.principal_point` existed: "half_size"), whatever the model YAML's default is now; an explicit
`model_overrides=[principal_point=...]` naming another is refused, as any other model change is."""

from __future__ import annotations

import lightning as L
import pytest
import torch
from _train_shards import tiny_overrides

from endo3r.training.train import compose, resume_checkpoint, run


class _Seen(L.Callback):
    """The convention of the network and of the criterion that train."""

    def __init__(self):
        self.seen: tuple[str, str] | None = None

    def on_train_start(self, trainer, pl_module):
        self.seen = (pl_module.net.cfg.principal_point, pl_module.criterion.principal_point)


def _cfg(shards, run_dir, steps: int, *extra: str):
    return compose(
        tiny_overrides(shards, run_dir, f"trainer.max_steps={steps}", "trainer.val_check_interval=1000", *extra)
    )


def _recorded_before_the_field(run_dir) -> None:
    path, _ = resume_checkpoint(run_dir)
    ckpt = torch.load(path, weights_only=False)
    del ckpt["hyper_parameters"]["model_cfg"]["principal_point"]
    torch.save(ckpt, path)


def test_a_resume_keeps_the_checkpoints_convention_and_refuses_an_override_changing_it(shards, tmp_path, caplog):
    run_dir = tmp_path / "run"
    run(_cfg(shards, run_dir, 1))
    _recorded_before_the_field(run_dir)
    seen = _Seen()
    with caplog.at_level("INFO", logger="endo3r.training.train"):
        run(_cfg(shards, run_dir, 2), callbacks=[seen])
    assert seen.seen == ("half_size", "half_size")
    assert "principal_point=half_size, as the run was trained (model=tiny has pixel_centre)" in caplog.text
    path, _ = resume_checkpoint(run_dir)
    assert torch.load(path, weights_only=False)["hyper_parameters"]["model_cfg"]["principal_point"] == "half_size"

    with pytest.raises(ValueError, match=r"model_overrides=\[principal_point=pixel_centre\]: the run was trained "):
        run(_cfg(shards, run_dir, 3, "model_overrides=[principal_point=pixel_centre]"))
    same = _Seen()
    run(_cfg(shards, run_dir, 3, "model_overrides=[principal_point=half_size]"), callbacks=[same])
    assert same.seen == ("half_size", "half_size")


def _checkpoint_recording(tmp_path, principal_point: str):
    """A file as read_checkpoint sees a Lightning checkpoint trained with `principal_point` (no weights needed)."""
    path = tmp_path / "last.ckpt"
    model_cfg = {"principal_point": principal_point}
    torch.save({"state_dict": {}, "hyper_parameters": {"model_cfg": model_cfg}, "global_step": 1}, path)
    return path


def test_an_override_given_by_interpolation_is_compared_resolved(tmp_path, monkeypatch):
    # the raw text `${oc.env:PP}` differs from every convention; its value is what the network is built with
    from endo3r.model.checkpoint import read_checkpoint
    from endo3r.model.config import load_model_config
    from endo3r.training.train import resumed_principal_point

    path = _checkpoint_recording(tmp_path, "half_size")
    cfg = compose(["model=tiny", r"model_overrides=['principal_point=\${oc.env:PP}']"])
    assert list(cfg.model_overrides) == ["principal_point=${oc.env:PP}"]  # reaches the model config unresolved
    monkeypatch.setenv("PP", "half_size")
    model_cfg = load_model_config(cfg.model, list(cfg.model_overrides)).to_dict()
    resumed = read_checkpoint(path)
    assert resumed_principal_point(resumed, cfg, model_cfg)["principal_point"] == "half_size"
    monkeypatch.setenv("PP", "pixel_centre")
    model_cfg = load_model_config(cfg.model, list(cfg.model_overrides)).to_dict()
    with pytest.raises(ValueError, match=r"model_overrides=\[principal_point=pixel_centre\]: the run was trained "):
        resumed_principal_point(resumed, cfg, model_cfg)


def test_a_recorded_convention_of_no_known_name_is_refused_naming_the_checkpoint(tmp_path):
    from endo3r.model.checkpoint import read_checkpoint
    from endo3r.model.config import load_model_config
    from endo3r.training.train import resumed_principal_point

    path = _checkpoint_recording(tmp_path, "centre")
    cfg = compose(["model=tiny"])
    model_cfg = load_model_config(cfg.model, []).to_dict()
    with pytest.raises(ValueError) as e:
        resumed_principal_point(read_checkpoint(path), cfg, model_cfg)
    assert str(e.value) == (
        f"{path}: its model config records principal_point='centre': expected one of ['pixel_centre', 'half_size']"
    )


def test_the_first_resume_of_a_config_recorded_before_the_field_shows_no_principal_point_change(tmp_path):
    # such a run trained with "half_size" (UNRECORDED_PRINCIPAL_POINT), which a resume keeps: no change to report
    import yaml

    from endo3r.training.train import save_config

    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"seed": 1, "model_config": {"enc_depth": 2}}))
    same = {"seed": 1, "model_config": {"enc_depth": 2, "principal_point": "half_size"}}
    assert save_config(tmp_path, same, resuming=True) == []
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"seed": 1, "model_config": {"enc_depth": 2}}))
    other = {"seed": 1, "model_config": {"enc_depth": 2, "principal_point": "pixel_centre"}}
    assert save_config(tmp_path, other, resuming=True) == [
        "model_config.principal_point: 'half_size' -> 'pixel_centre'"
    ]
