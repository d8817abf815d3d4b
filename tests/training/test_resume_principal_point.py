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
