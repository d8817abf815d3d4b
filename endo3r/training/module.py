"""`Endo3RLitModule`: trains the plain `Endo3R` network with the supervision-masked criterion (Endo3R paper §2.4).

The network is built inside from a plain model-config dict, and every constructor argument saved with
`save_hyperparameters` is a plain container, so checkpoints load with `torch.load(weights_only=True)`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import nn

from endo3r.model.config import ModelConfig
from endo3r.model.endo3r import Endo3R

log = logging.getLogger(__name__)


@dataclass
class OptimConfig:
    """`optim:` section: AdamW with linear warmup then a half-cycle cosine (Spann3R's training defaults)."""

    lr: float = 5e-5
    """Peak learning rate."""
    min_lr: float = 1e-6
    """Learning rate at the end of the cosine."""
    weight_decay: float = 0.05
    """AdamW weight decay (not applied to biases and 1-D parameters such as norms)."""
    betas: list[float] = field(default_factory=lambda: [0.9, 0.95])
    """AdamW betas."""
    warmup_steps: int = 1000
    """Optimiser steps of linear warmup from 0 to `lr`."""


@dataclass
class LossConfig:
    """`loss:` section, handed to `endo3r.losses.Criterion(weights=..., **options)`."""

    weights: dict[str, float] = field(default_factory=lambda: {"flow": 0.1, "depth": 1.0, "conf": 1.0})
    """Term weights (lambda1 flow, lambda2 depth, lambda3 conf); 0 or null skips a term."""
    options: dict[str, Any] = field(default_factory=dict)
    """Further keyword options of the criterion's terms."""


def lr_factor(step: int, warmup_steps: int, total_steps: int, lr: float, min_lr: float) -> float:
    """Multiplier of `lr` at optimiser step `step`: linear warmup, then half-cycle cosine down to `min_lr`."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return (min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * progress))) / lr


def param_groups(net: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: decay on matrices, none on biases and 1-D parameters (norms, embeddings of size 1)."""
    decay, no_decay = [], []
    for name, p in net.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def frame0_depth_metrics(pred: dict, batch: dict) -> list[dict[str, float]]:
    """Depth metrics of frame 0 after a per-clip median scale, for clips with valid GT/stereo depth.

    Frame 0 is the world frame, so its depth is the z of its predicted pointmap with no pose estimate involved.

    Returns:
        One metrics dict (`endo3r.evaluation.metrics.depth_metrics`) per clip that has valid depth.
    """
    from endo3r.evaluation.metrics import depth_metrics

    z = pred["pts3d_world"][:, 0, ..., 2].detach().float().cpu().numpy()
    gt = batch["depth"][:, 0].detach().cpu().numpy()
    valid = batch["depth_valid"][:, 0].detach().cpu().numpy()
    out = []
    for b in range(z.shape[0]):
        m = valid[b] & np.isfinite(z[b]) & (z[b] > 0)
        if not m.any():
            continue
        scale = np.median(gt[b][m]) / np.median(z[b][m])
        out.append(depth_metrics(z[b] * scale, gt[b], m))
    return out


class Endo3RLitModule(L.LightningModule):
    """Lightning wrapper around `Endo3R` and the criterion.

    Args:
        model_cfg: `ModelConfig` fields as a plain dict.
        loss_cfg: `LossConfig` fields as a plain dict.
        optim_cfg: `OptimConfig` fields as a plain dict.
        init_ckpt: DUSt3R / MonST3R / Spann3R / Endo3R file loaded when a fresh (not resumed) fit starts.
        criterion: a callable `(pred, batch) -> (loss, details)` to use instead of `endo3r.losses.Criterion`
            (tests); not saved in the checkpoint.
        val_names: dataset id of each validation dataloader index (default: asked from the datamodule).
    """

    def __init__(
        self,
        model_cfg: dict,
        loss_cfg: dict,
        optim_cfg: dict,
        init_ckpt: str | None = None,
        criterion: Callable | None = None,
        val_names: list[str] | None = None,
    ):
        super().__init__()
        self.save_hyperparameters(ignore=["criterion", "val_names"], logger=False)
        self.net = Endo3R(ModelConfig(**model_cfg))
        self.loss_cfg = LossConfig(**loss_cfg)
        self.optim_cfg = OptimConfig(**optim_cfg)
        o = self.optim_cfg
        if len(o.betas) != 2:
            raise ValueError(f"config key optim.betas must have 2 values, got {o.betas}")
        # the schedule is a multiplier of lr (lr_factor divides by it): a zero lr would fail deep inside Lightning
        if not (o.lr > 0 and 0 <= o.min_lr <= o.lr and o.warmup_steps >= 0 and o.weight_decay >= 0):
            raise ValueError(
                "config keys optim.lr > 0, 0 <= optim.min_lr <= optim.lr, optim.warmup_steps >= 0 and "
                f"optim.weight_decay >= 0 are required (got lr={o.lr}, min_lr={o.min_lr}, "
                f"warmup_steps={o.warmup_steps}, weight_decay={o.weight_decay})"
            )
        if criterion is None:
            from endo3r.losses import Criterion

            criterion = Criterion(weights=dict(self.loss_cfg.weights), **self.loss_cfg.options)
        self.criterion = criterion
        self.init_ckpt = init_ckpt
        self._val_names = val_names

    def load_init(self) -> None:
        """Load `init_ckpt` (if set) into the network: whatever matches by name and shape."""
        if self.init_ckpt:
            from endo3r.model.checkpoint import load_checkpoint

            report = load_checkpoint(self.net, self.init_ckpt)
            log.info("initialised from %s: %s", self.init_ckpt, report.summary())

    def on_fit_start(self) -> None:
        # Lightning has restored a resumed run's checkpoint by now (trainer.ckpt_path is only known from here on), so
        # the init file is read for a fresh run only; in-place loading keeps the optimiser's parameter references.
        if not self.trainer.ckpt_path:
            self.load_init()

    def forward(self, rgb: torch.Tensor) -> dict:
        """rgb (B, T, 3, H, W) in [-1, 1] -> the `Endo3R` output dict (append-all training memory)."""
        return self.net(rgb)

    def _loss(self, batch: dict) -> tuple[dict, torch.Tensor, dict[str, float]]:
        pred = self.net(batch["rgb"])
        loss, details = self.criterion(pred, batch)
        finite = bool(torch.isfinite(loss))
        everywhere = finite
        trainer = self._trainer
        if trainer is not None and trainer.world_size > 1:
            # One rank raising alone would leave the others blocked in the gradient all-reduce until the collective
            # times out (30 min); agreeing first makes every rank stop at the same step.
            everywhere = trainer.strategy.reduce_boolean_decision(finite, all=True)
        if not finite:
            where = [(m.get("dataset"), m.get("sequence"), m.get("frames", [None])[0]) for m in batch["meta"]]
            raise FloatingPointError(f"non-finite loss {loss.item()} (terms {details}) on clips {where}")
        if not everywhere:
            raise FloatingPointError(f"another rank had a non-finite loss at global step {trainer.global_step}")
        return pred, loss, details

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        _, loss, details = self._loss(batch)
        bs = batch["rgb"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        for k, v in details.items():
            if k != "loss":  # the valid-pixel counts (`<term>/n`) too: a term with no pixels teaches nothing
                self.log(f"train/{k}", float(v), batch_size=bs)
        return loss

    def val_name(self, dataloader_idx: int) -> str:
        """Dataset id of validation dataloader `dataloader_idx`."""
        if self._val_names is None:
            dm = getattr(self._trainer, "datamodule", None) if self._trainer is not None else None
            self._val_names = list(getattr(dm, "val_names", []) or [])
        if dataloader_idx < len(self._val_names):
            return self._val_names[dataloader_idx]
        return f"loader{dataloader_idx}"

    def validation_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> None:
        pred, loss, details = self._loss(batch)
        name, bs = self.val_name(dataloader_idx), batch["rgb"].shape[0]
        # Every rank runs the same validation batches (endo3r.training.data), so each logs the same keys in the same
        # order: the collective of sync_dist cannot hang, and the synced mean equals the single-device value.
        opts = {"batch_size": bs, "add_dataloader_idx": False, "on_epoch": True, "on_step": False, "sync_dist": True}
        self.log(f"val/{name}/loss", loss, **opts)
        for k, v in details.items():
            if k != "loss" and not k.endswith("/n"):
                self.log(f"val/{name}/{k}", float(v), **opts)
        per_clip = frame0_depth_metrics(pred, batch)
        for metric in ("abs_rel", "rmse", "delta1"):
            if per_clip:
                mean = float(np.mean([m[metric] for m in per_clip]))
                self.log(f"val/{name}/depth0_{metric}", mean, **{**opts, "batch_size": len(per_clip)})

    def configure_optimizers(self):
        o = self.optim_cfg
        opt = torch.optim.AdamW(param_groups(self.net, o.weight_decay), lr=o.lr, betas=tuple(o.betas))
        total = int(self.trainer.max_steps) if self.trainer.max_steps and self.trainer.max_steps > 0 else None
        if total is None:
            total = int(self.trainer.estimated_stepping_batches)
        # A plain function (not a callable object) keeps the scheduler's state_dict free of pickled objects.
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: lr_factor(step, o.warmup_steps, total, o.lr, o.min_lr)
        )
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}
