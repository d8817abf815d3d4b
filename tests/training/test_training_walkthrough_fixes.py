"""Fixes of a training walkthrough: a resume or init_ckpt that does not fit the network is refused before the run
folder is written, `~` in checkpoint paths, unsupported trainer.precision and all-zero loss weights refused, the
accelerator checked before the data, interrupt checkpoints not piling up."""

from __future__ import annotations

import re

import lightning as L
import pytest
import torch
from _train_shards import tiny_overrides

from endo3r.geometry.camera import PIXEL_CENTRE
from endo3r.losses import Criterion
from endo3r.model.checkpoint import read_checkpoint
from endo3r.model.config import load_model_config
from endo3r.training import train
from endo3r.training.module import Endo3RLitModule
from endo3r.training.train import PRECISIONS, check_loss_weights, compose, resume_checkpoint, run

CONF_ONLY = "loss.weights={flow: 0.0, depth: 0.0, conf: 1.0}"
QUIET = ["trainer.val_check_interval=100", CONF_ONLY]


def _tiny(shards, run_dir, *extra: str):
    return compose(tiny_overrides(shards, run_dir, *QUIET, *extra))


def _launches(run_dir) -> int:
    path = run_dir / "provenance.jsonl"
    return len(path.read_text().splitlines()) if path.is_file() else 0


# 1. a resume or init_ckpt of another model size -------------------------------------------------------------------


def test_resume_with_another_model_size_is_refused_before_anything_is_written(shards, tmp_path):
    run_dir = tmp_path / "run"
    run(_tiny(shards, run_dir, "trainer.max_steps=2"))
    config, launches = (run_dir / "config.yaml").read_text(), _launches(run_dir)
    deeper = _tiny(shards, run_dir, "trainer.max_steps=4", "model_overrides=[enc_depth=3]")
    with pytest.raises(ValueError, match=r"cannot resume .*last\.ckpt with model=tiny") as err:
        run(deeper)
    message = str(err.value)
    assert "model_overrides=['enc_depth=3']" in message
    assert "enc_depth: 2 -> 3 (checkpoint -> this launch)" in message
    assert "drop the override" in message and "a new run_dir=" in message
    # the walkthrough's crash came after both of these were rewritten
    assert (run_dir / "config.yaml").read_text() == config and _launches(run_dir) == launches


def test_a_model_config_change_that_keeps_the_weights_resumes(shards, tmp_path):
    run_dir = tmp_path / "run"
    run(_tiny(shards, run_dir, "trainer.max_steps=1"))
    # dropout has no weights: the check lets it through and Lightning restores the run, which goes on to step 2
    trainer = run(_tiny(shards, run_dir, "trainer.max_steps=2", "model_overrides=[mem_dropout=0.3]"))
    assert trainer.global_step == 2 and resume_checkpoint(run_dir)[1] == 2


def test_an_init_ckpt_of_another_model_size_writes_no_run_folder(shards, tmp_path):
    other = tmp_path / "other.pth"
    wide = load_model_config("tiny", ["enc_embed_dim=32", "dec_embed_dim=32"]).to_dict()
    torch.save({"model": Endo3RLitModule(wide, {}, {}).net.state_dict()}, other)
    run_dir = tmp_path / "run"
    with pytest.raises(ValueError, match=rf"config key init_ckpt: {re.escape(str(other))} \(spann3r layout\)"):
        run(_tiny(shards, run_dir, f"init_ckpt={other}", "trainer.max_steps=1"))
    assert not (run_dir / "config.yaml").exists() and _launches(run_dir) == 0


def test_a_non_finite_init_ckpt_writes_no_run_folder(shards, tmp_path):
    # it was only caught when the fit started, after config.yaml and a provenance line were written
    bad = tmp_path / "nan.pth"
    weights = Endo3RLitModule(load_model_config("tiny").to_dict(), {}, {}).net.state_dict()
    next(v for v in weights.values() if v.is_floating_point()).fill_(float("nan"))
    torch.save({"model": weights}, bad)
    run_dir = tmp_path / "run"
    with pytest.raises(ValueError, match=r"config key init_ckpt: .*nan\.pth: 1 weight tensor\(s\) are non-finite"):
        run(_tiny(shards, run_dir, f"init_ckpt={bad}", "trainer.max_steps=1"))
    assert not (run_dir / "config.yaml").exists() and _launches(run_dir) == 0


# 2. `~` in checkpoint paths ----------------------------------------------------------------------------------------


def test_a_checkpoint_path_with_a_tilde_is_read_from_the_home_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    torch.save({"model": {"w": torch.ones(2)}}, tmp_path / "x.pth")
    # reconstruct / eval `ckpt=` and training's init_ckpt all read through read_checkpoint
    ckpt = read_checkpoint("~/x.pth")
    assert ckpt.path == str(tmp_path / "x.pth") and torch.equal(ckpt.state_dict["w"], torch.ones(2))


# 3. trainer.precision -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["bf16-true", "64-true", "16-true", "transformer-engine"])
def test_unsupported_precision_is_refused_naming_the_key_and_the_valid_values(value):
    with pytest.raises(ValueError, match=rf"config key trainer\.precision: '{value}' is not supported") as err:
        compose([f"trainer.precision={value}"])
    assert "expected one of 32-true, bf16-mixed, 16-mixed" in str(err.value)


@pytest.mark.parametrize("value", [*PRECISIONS, "32", "bf16"])
def test_supported_precisions_and_their_short_names_pass(value):
    assert compose([f"trainer.precision={value}"]).trainer.precision == value


# 4. all loss weights zero ------------------------------------------------------------------------------------------


def test_all_loss_weights_zero_is_refused_before_anything_is_written(shards, tmp_path):
    run_dir = tmp_path / "run"
    zero = ["loss.weights.flow=0", "loss.weights.depth=0", "loss.weights.conf=0"]
    cfg = compose(tiny_overrides(shards, run_dir, "trainer.max_steps=1", *zero))  # old code: trained it silently
    zeros = r"loss\.weights\.flow=0\.0, loss\.weights\.depth=0\.0, loss\.weights\.conf=0\.0"
    with pytest.raises(ValueError, match=rf"config keys {zeros}: every loss term is off"):
        run(cfg)
    assert not run_dir.exists()


def test_loss_weights_null_or_missing_count_as_criterion_reads_them():
    with pytest.raises(ValueError, match="every loss term is off"):
        check_loss_weights(Criterion(weights={"flow": None, "depth": 0.0, "conf": None}, principal_point=PIXEL_CENTRE))
    # conf missing: its default weight 1.0
    check_loss_weights(Criterion(weights={"flow": 0.0, "depth": 0.0}, principal_point=PIXEL_CENTRE))
    check_loss_weights(Criterion(weights={"flow": 0.1, "depth": 0.0, "conf": 0.0}, principal_point=PIXEL_CENTRE))


# 5. the accelerator before the data ------------------------------------------------------------------------------


def test_no_gpu_for_the_full_model_is_said_before_the_missing_data(tmp_path, monkeypatch):
    monkeypatch.setattr(train, "accelerator_found", lambda: "cpu")
    cfg = compose(["model=full", f"run_dir={tmp_path / 'run'}", f"cache_root={tmp_path / 'no_cache'}"])
    # before the fix: FileNotFoundError "no finished pack output ... make prepare-data"
    with pytest.raises(ValueError, match="trainer.accelerator=auto found no GPU"):
        run(cfg)


# 6. checkpoints saved on an interrupt ------------------------------------------------------------------------------


class _CtrlC(L.Callback):
    """Ctrl-C at the end of optimiser step `at`."""

    def __init__(self, at: int):
        self.at = at

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.at:
            raise KeyboardInterrupt


def _steps(run_dir) -> list[int]:
    names = (p.name for p in (run_dir / "checkpoints").glob("epoch=*-step=*.ckpt"))
    return sorted(int(re.search(r"step=(\d+)", n).group(1)) for n in names)


def test_interrupt_checkpoints_do_not_pile_up_and_resume_takes_the_newest(shards, tmp_path):
    run_dir = tmp_path / "run"
    cfg = _tiny(shards, run_dir, "trainer.max_steps=8", "trainer.checkpoint_every_n_steps=3")
    last = run_dir / "checkpoints" / "last.ckpt"
    with pytest.raises(SystemExit):
        run(cfg, callbacks=[_CtrlC(2)])
    # before the fix: epoch=0-step=2.ckpt beside last.ckpt, the same step twice
    assert _steps(run_dir) == [] and resume_checkpoint(run_dir) == (last, 2)
    with pytest.raises(SystemExit):
        run(cfg, callbacks=[_CtrlC(4)])  # resumes at 2, saves the periodic step 3, stopped at 4
    assert _steps(run_dir) == [3] and resume_checkpoint(run_dir) == (last, 4)
