"""Training learns: a short fit of the tiny model on one fixed batch of real shards lowers its loss, and the weights
it ends with survive the export to Spann3R's layout (`python -m endo3r.export.checkpoint`) bit for bit."""

from __future__ import annotations

import logging

import lightning as L
import torch
from _train_shards import first_clips

from endo3r.model.checkpoint import load_checkpoint
from endo3r.model.config import load_model_config
from endo3r.model.endo3r import Endo3R
from endo3r.training.callbacks import ProgressLog
from endo3r.training.module import Endo3RLitModule

STEPS = 30


@torch.no_grad()
def eval_loss(module: Endo3RLitModule, batch: dict) -> tuple[float, float]:
    """(total loss, mean pointmap distance `conf/regr`) of `batch` with the network in eval mode (deterministic)."""
    was_training = module.training
    module.eval()
    _, loss, details = module._loss(batch)
    module.train(was_training)
    return float(loss), float(details["conf/regr"])


def test_short_fit_lowers_the_loss_on_fixed_data(shards, tmp_path, caplog):
    torch.manual_seed(0)
    batch = first_clips(shards.cache)
    assert bool(batch["sup"]["conf"].all())  # the synthetic clips have GT depth and T_wc: L_conf supervises them
    module = Endo3RLitModule(
        model_cfg=load_model_config("tiny").to_dict(),
        loss_cfg={"weights": {"flow": 0.0, "depth": 0.0, "conf": 1.0}},
        optim_cfg={"lr": 1e-3, "min_lr": 1e-5, "warmup_steps": 5},
    )
    loss0, regr0 = eval_loss(module, batch)
    loader = torch.utils.data.DataLoader([batch] * STEPS, batch_size=None, collate_fn=lambda b: b)
    trainer = L.Trainer(
        max_steps=STEPS,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        gradient_clip_val=1.0,
        callbacks=[ProgressLog(every=10)],
        default_root_dir=str(tmp_path),
    )
    with caplog.at_level(logging.INFO, logger="endo3r.training.callbacks"):
        trainer.fit(module, train_dataloaders=loader)
    assert trainer.global_step == STEPS
    loss1, regr1 = eval_loss(module, batch)
    # The pointmap error (>= 0, the part of L_conf the confidence cannot trade away) must fall clearly, and the
    # total with it; from random init it falls several-fold within these steps.
    print(f"L_conf {loss0:.4f} -> {loss1:.4f}, conf/regr {regr0:.4f} -> {regr1:.4f}")
    assert regr1 < 0.7 * regr0, (regr0, regr1)
    assert loss1 < loss0, (loss0, loss1)
    assert any(f"step {STEPS}/{STEPS}" in r.getMessage() for r in caplog.records)

    # The trained weights through the export CLI: a fresh network loads every key and predicts the same.
    from endo3r.export.checkpoint import main as export_main

    ckpt = tmp_path / "last.ckpt"
    trainer.save_checkpoint(str(ckpt))
    out = tmp_path / "weights.pth"
    assert export_main([str(ckpt), str(out)]) == 0
    data = torch.load(out, map_location="cpu", weights_only=True)
    assert set(data) == {"model", "model_config"}  # the released layout, plus the config it was trained with
    net = Endo3R(load_model_config("tiny"))
    report = load_checkpoint(net, out)
    assert report.missing == [] and report.unexpected == [] and report.mismatched == []
    module.net.eval()
    with torch.no_grad():
        a = module.net(batch["rgb"])["pts3d_world"]
        b = net.eval()(batch["rgb"])["pts3d_world"]
    assert torch.equal(a, b)
