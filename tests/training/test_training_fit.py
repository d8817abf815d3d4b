"""Training config, schedule, a 2-step fit on the tiny shards and resume from last.ckpt through the entry point."""

from __future__ import annotations

import io
import json
import logging
import math
import sys

import pytest
import torch
from _train_shards import tiny_overrides

from endo3r.paths import configs_dir
from endo3r.training.module import lr_factor, param_groups
from endo3r.training.train import (
    checkpoint_step,
    compose,
    config_diff,
    finished_step,
    main,
    run,
)
from tests._hints import clone_folder

TRAIN_CONFIGS = configs_dir() / "train"


class _Terminal(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self) -> bool:
        return True


def test_compose_layers_and_interpolation():
    cfg = compose(["mix=hybrid", "exp=debug", "optim.lr=2e-4"])
    assert cfg.run_dir == "runs/hybrid/debug"
    assert cfg.model == "tiny" and cfg.trainer.max_steps == 20  # from configs/train/debug.yaml
    assert cfg.optim.lr == 2e-4 and cfg.optim.weight_decay == 0.05 and cfg.optim.betas == [0.9, 0.95]
    assert compose(["exp=other"]).model == "full"  # no overlay file: default.yaml only


def test_compose_refuses_a_misspelt_key_listing_the_valid_ones():
    with pytest.raises(ValueError, match=r"command line.*unknown key 'lrr'.*'lr'.*'weight_decay'"):
        compose(["optim.lrr=1"])
    with pytest.raises(ValueError, match="must look like key=value"):
        compose(["optim.lr"])
    with pytest.raises(ValueError, match="trainer.max_steps"):
        compose(["trainer.max_steps=many"])


def test_every_shipped_train_config_composes():
    for path in sorted(TRAIN_CONFIGS.glob("*.yaml")):
        compose([f"exp={path.stem}"])


def test_lr_schedule_warmup_then_half_cosine():
    lr, min_lr, warm, total = 1e-3, 1e-5, 10, 110
    values = [lr * lr_factor(s, warm, total, lr, min_lr) for s in range(total + 1)]
    assert values[0] == pytest.approx(lr / warm) and values[warm - 1] == pytest.approx(lr)
    assert values[warm] == pytest.approx(lr)
    assert values[warm + 50] == pytest.approx((lr + min_lr) / 2)
    assert values[total] == pytest.approx(min_lr)
    assert all(a >= b for a, b in zip(values[warm:], values[warm + 1 :]))
    assert lr * lr_factor(3, 0, 4, lr, min_lr) == pytest.approx(
        min_lr + (lr - min_lr) * 0.5 * (1 + math.cos(0.75 * math.pi))
    )


def test_no_weight_decay_on_biases_and_norms():
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4))
    decay, no_decay = param_groups(net, 0.05)
    assert decay["weight_decay"] == 0.05 and no_decay["weight_decay"] == 0.0
    assert [p.shape for p in decay["params"]] == [torch.Size([4, 3])]
    assert len(no_decay["params"]) == 3


def test_config_diff_lists_changed_leaves():
    old = {"trainer": {"max_steps": 2, "precision": "32-true"}, "mix": "a"}
    new = {"trainer": {"max_steps": 4, "precision": "32-true"}, "mix": "a", "seed": 1}
    assert config_diff(old, new) == ["seed: '<absent>' -> 1", "trainer.max_steps: 2 -> 4"]


def test_two_steps_train_with_finite_loss_and_change_the_weights(shards, tmp_path):
    import lightning as L

    from endo3r.model.config import load_model_config
    from endo3r.training.data import DataConfig, Endo3RDataModule
    from endo3r.training.module import Endo3RLitModule

    L.seed_everything(0)
    cfg = compose(tiny_overrides(shards, tmp_path))
    dm = Endo3RDataModule(cfg.mix, cfg.cache_root, cfg.data, cfg.configs_dir)
    assert isinstance(dm.cfg, DataConfig)
    module = Endo3RLitModule(
        load_model_config("tiny").to_dict(), {"weights": {"flow": 0.1, "depth": 1.0, "conf": 1.0}}, {"lr": 1e-3}
    )
    before = {k: v.detach().clone() for k, v in module.net.named_parameters()}
    trainer = L.Trainer(
        max_steps=2,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        limit_val_batches=0,
        log_every_n_steps=1,
    )
    trainer.fit(module, datamodule=dm)
    assert trainer.global_step == 2
    metrics = trainer.callback_metrics
    assert torch.isfinite(metrics["train/loss"]) and metrics["train/loss"] > 0
    assert {"train/conf", "train/flow", "train/depth"} <= set(metrics)
    changed = [k for k, v in module.net.named_parameters() if not torch.equal(v.detach(), before[k])]
    assert len(changed) > 0.5 * len(before), f"only {len(changed)} of {len(before)} parameters moved"


def _save_init(path) -> dict:
    """A Spann3R/Endo3R-style checkpoint file ({'model': state_dict}) of a freshly initialised tiny network."""
    from endo3r.model.config import load_model_config
    from endo3r.model.endo3r import Endo3R

    torch.manual_seed(123)
    sd = Endo3R(load_model_config("tiny")).state_dict()
    torch.save({"model": sd}, path)
    return sd


def test_init_checkpoint_is_loaded_for_a_fresh_fit(tmp_path):
    from endo3r.model.config import load_model_config
    from endo3r.training.module import Endo3RLitModule

    sd = _save_init(tmp_path / "init.pth")
    torch.manual_seed(0)
    module = Endo3RLitModule(load_model_config("tiny").to_dict(), {}, {}, init_ckpt=str(tmp_path / "init.pth"))
    key = "dust3r.patch_embed.proj.weight"
    assert not torch.equal(module.net.state_dict()[key], sd[key])
    module.load_init()
    assert all(torch.equal(v, sd[k]) for k, v in module.net.state_dict().items())


def test_rerun_resumes_from_last_checkpoint(shards, tmp_path, capsys, caplog):
    run_dir, init = tmp_path / "run", tmp_path / "init.pth"
    _save_init(init)
    first = run(compose(tiny_overrides(shards, run_dir, "trainer.max_steps=2", f"init_ckpt={init}")))
    assert first.global_step == 2
    last = run_dir / "checkpoints" / "last.ckpt"
    assert last.is_file() and (run_dir / "config.yaml").is_file()
    ckpt = torch.load(last, map_location="cpu", weights_only=True)  # plain hparams: no pickled objects
    assert ckpt["global_step"] == 2
    assert ckpt["hyper_parameters"]["model_cfg"]["enc_embed_dim"] == 64
    assert set(ckpt["hyper_parameters"]) == {"model_cfg", "loss_cfg", "optim_cfg", "init_ckpt"}
    capsys.readouterr()
    init.unlink()  # a resumed run restores last.ckpt and never reads the init file again

    with caplog.at_level(logging.WARNING, logger="endo3r.training.train"):
        second = run(compose(tiny_overrides(shards, run_dir, "trainer.max_steps=4", f"init_ckpt={init}")))
    out = capsys.readouterr().out
    assert second.ckpt_path is not None and second.ckpt_path.endswith("last.ckpt")
    assert second.global_step == 4
    assert f"run folder: {run_dir}" in out
    from endo3r.cli import display_path, next_command

    shown = display_path(last)
    assert f"next: {next_command('eval', f'ckpt={shown}', 'dataset=<id>')}" in out
    # the config change is reported once (a warning), not also printed
    diffs = [r for r in caplog.records if "differs from" in r.getMessage()]
    assert len(diffs) == 1 and "trainer.max_steps: 2 -> 4" in diffs[0].getMessage()
    assert "trainer.max_steps: 2 -> 4" not in out
    # A rerun whose max_steps the run has reached trains nothing and leaves the run folder as it is.
    saved = {name: (run_dir / name).read_bytes() for name in ("config.yaml", "provenance.jsonl")}
    ckpt_mtime = last.stat().st_mtime_ns
    assert main(tiny_overrides(shards, run_dir, "trainer.max_steps=4", "seed=5")) == 0
    assert "the run is already at step 4 >= max_steps 4; nothing to do" in capsys.readouterr().out
    assert {name: (run_dir / name).read_bytes() for name in saved} == saved and last.stat().st_mtime_ns == ckpt_mtime
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 4
    # Each launch recorded the code and software that trained it.
    launches = [json.loads(line) for line in (run_dir / "provenance.jsonl").read_text().splitlines()]
    assert [e["launch"] for e in launches] == ["start", "resume"]
    assert all(e["torch"] == torch.__version__ and e["lightning"] and "commit" in e for e in launches)
    # Validation ran on the held-out sequence (val_check_interval=2), logged per dataset.
    assert "val/synthetic/loss" in second.callback_metrics
    assert "val/synthetic/depth0_abs_rel" in second.callback_metrics
    # The trained weights feed reconstruct / eval / demo: the one checkpoint loader reads Lightning's last.ckpt.
    from endo3r.model.checkpoint import load_checkpoint
    from endo3r.model.config import load_model_config
    from endo3r.model.endo3r import Endo3R

    net = Endo3R(load_model_config("tiny"))
    report = load_checkpoint(net, last)
    assert not report.missing and not report.unexpected and len(report.loaded) == len(net.state_dict())
    state = torch.load(last, map_location="cpu", weights_only=True)["state_dict"]
    assert all(torch.equal(v, state["net." + k]) for k, v in net.state_dict().items())
    # ... and brings its own model config, so `make reconstruct ARGS="ckpt=.../last.ckpt"` needs nothing else.
    from endo3r.options import ReconstructorOptions, load_model

    auto = load_model(ReconstructorOptions(ckpt=str(last)), "test")
    assert auto.cfg.enc_embed_dim == 64 and all(torch.equal(v, state["net." + k]) for k, v in auto.state_dict().items())


def test_a_launch_that_fails_on_missing_data_keeps_the_saved_config(shards, tmp_path, monkeypatch):
    monkeypatch.chdir(clone_folder(tmp_path, own_venv=True))  # hints in a clone's make form: the form under test
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    previous = "mix: synthetic\nnote: the config of the run that happened\n"
    (run_dir / "config.yaml").write_text(previous)
    empty = tmp_path / "empty_cache"
    bad = compose([*tiny_overrides(shards, run_dir), f"cache_root={empty}"])
    with pytest.raises(FileNotFoundError, match="no finished pack output.*make prepare-data MIX=synthetic"):
        run(bad)
    assert (run_dir / "config.yaml").read_text() == previous
    fresh = tmp_path / "fresh"
    with pytest.raises(FileNotFoundError):
        run(compose([*tiny_overrides(shards, fresh), f"cache_root={empty}"]))
    assert not (fresh / "config.yaml").exists()  # no record of a run that never started


def test_rerun_past_max_steps_says_so_and_exits_0(shards, tmp_path, capsys):
    run_dir = tmp_path / "run"
    last = run_dir / "checkpoints" / "last.ckpt"
    last.parent.mkdir(parents=True)
    torch.save({"global_step": 7, "state_dict": {"w": torch.zeros(3)}}, last)
    assert checkpoint_step(last) == 7
    assert finished_step(compose(tiny_overrides(shards, run_dir, "trainer.max_steps=7"))) == 7
    assert finished_step(compose(tiny_overrides(shards, run_dir, "trainer.max_steps=8"))) is None
    assert finished_step(compose(tiny_overrides(shards, tmp_path / "new", "trainer.max_steps=1"))) is None
    empty = tmp_path / "no_cache"  # the data is never looked at: the run is done
    assert main([*tiny_overrides(shards, run_dir, "trainer.max_steps=5"), f"cache_root={empty}"]) == 0
    assert "the run is already at step 7 >= max_steps 5; nothing to do" in capsys.readouterr().out
    assert sorted(p.name for p in run_dir.rglob("*")) == ["checkpoints", "last.ckpt"]
    # one step further than reached: it resumes, and then fails on the (missing) data as a real launch would
    assert main([*tiny_overrides(shards, run_dir, "trainer.max_steps=8"), f"cache_root={empty}"]) == 2
    assert "no finished pack output" in capsys.readouterr().err
    (run_dir / "checkpoints" / "broken.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="broken.ckpt: cannot read it as a Lightning checkpoint"):
        checkpoint_step(run_dir / "checkpoints" / "broken.ckpt")


def test_progress_bar_describes_the_step_bound_not_a_negative_epoch(monkeypatch):
    import lightning as L

    from endo3r.training.train import TrainerConfig, _progress_bar

    pytest.importorskip("rich")
    monkeypatch.setattr(sys, "stdout", _Terminal())  # the bar is drawn
    (bar,) = _progress_bar(TrainerConfig(max_steps=20))
    trainer = L.Trainer(max_steps=20, max_epochs=-1, callbacks=[bar], logger=False, accelerator="cpu", devices=1)
    assert trainer.progress_bar_callback is bar and trainer.max_epochs == -1
    bar.setup(trainer, None, "fit")
    text = bar._get_train_description(1)
    assert text.strip() == "Epoch 1 (max_steps 20)" and "-" not in text
    assert _progress_bar(TrainerConfig(enable_progress_bar=False)) == []


def test_no_progress_bar_is_drawn_into_a_log(monkeypatch):
    # Lightning's tqdm bar (without rich) wrote a carriage-return redraw per step into a SLURM job's log; its bars
    # write to stdout, so a terminal on stderr alone (`... > train.log`) draws none
    from endo3r.training.train import TrainerConfig, _progress_bar, _shows_bar

    monkeypatch.setattr(sys, "stdout", io.StringIO())
    monkeypatch.setattr(sys, "stderr", _Terminal())
    assert not _shows_bar(TrainerConfig()) and _progress_bar(TrainerConfig()) == []
    monkeypatch.setattr(sys, "stdout", _Terminal())
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert _shows_bar(TrainerConfig()) and not _shows_bar(TrainerConfig(enable_progress_bar=False))


@pytest.mark.parametrize("bad", [{"lr": 0.0}, {"min_lr": 1e-3, "lr": 1e-4}, {"warmup_steps": -5}])
def test_bad_optim_config_is_an_error_naming_the_keys(bad):
    """optim.lr = 0 used to pass construction and die in the schedule (lr_factor divides by lr) inside Lightning."""
    from endo3r.model.config import load_model_config
    from endo3r.training.module import Endo3RLitModule

    with pytest.raises(ValueError, match=r"optim\.lr > 0, 0 <= optim\.min_lr <= optim\.lr, optim\.warmup_steps"):
        Endo3RLitModule(load_model_config("tiny").to_dict(), {}, bad)


def test_a_non_finite_loss_on_any_rank_stops_every_rank_at_that_step():
    """Under DDP the ranks agree on finiteness before raising: a rank whose own loss is finite stops too (instead
    of waiting in the gradient all-reduce for a rank that raised alone until the collective times out)."""
    from types import SimpleNamespace

    from endo3r.model.config import load_model_config
    from endo3r.training.module import Endo3RLitModule

    values = iter([1.0, float("nan")])

    def criterion(pred, batch):
        return torch.tensor(next(values)), {}

    module = Endo3RLitModule(load_model_config("tiny").to_dict(), {}, {}, criterion=criterion)
    batch = {"rgb": torch.zeros(1, 2, 3, 32, 32), "meta": [{"dataset": "d", "sequence": "s", "frames": [7, 8]}]}
    decisions = []

    def reduce_boolean_decision(decision, all=True):
        decisions.append((decision, all))
        return False  # the other rank's loss was not finite

    module._trainer = SimpleNamespace(
        world_size=2, global_step=5, strategy=SimpleNamespace(reduce_boolean_decision=reduce_boolean_decision)
    )
    with pytest.raises(FloatingPointError, match="another rank had a non-finite loss at global step 5"):
        module._loss(batch)  # this rank's loss is finite
    with pytest.raises(FloatingPointError, match=r"non-finite loss nan .* clips \[\('d', 's', 7\)\]"):
        module._loss(batch)  # this rank's own loss is not
    assert decisions == [(True, True), (False, True)]
