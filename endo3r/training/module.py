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

from endo3r.cli import next_command
from endo3r.model.checkpoint import nonfinite_tensors
from endo3r.model.config import ModelConfig
from endo3r.model.endo3r import Endo3R
from endo3r.training.callbacks import nonfinite_resume_message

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

    weights: dict[str, float | None] = field(default_factory=lambda: {"flow": 0.1, "depth": 1.0, "conf": 1.0})
    """Term weights (lambda1 flow, lambda2 depth, lambda3 conf); 0 or null skips a term."""
    options: dict[str, Any] = field(default_factory=dict)
    """Further keyword options of the criterion's terms."""


def build_criterion(loss: LossConfig, principal_point: str):
    """The `Criterion` of a `loss:` section, estimating its cameras with `principal_point`, the convention of the
    network being trained (`ModelConfig.principal_point`): the weights learn the cameras their losses fit."""
    from endo3r.losses import Criterion

    if "principal_point" in loss.options:  # one place for it: the network's config, which its checkpoints record
        raise ValueError(
            f"config key loss.options.principal_point={loss.options['principal_point']!r}: the convention belongs "
            "to the network (model.principal_point); set it with model_overrides=[principal_point=<pixel_centre|"
            "half_size>] and drop it from loss.options"
        )
    return Criterion(weights=dict(loss.weights), principal_point=principal_point, **loss.options)


def lr_factor(step: int, warmup_steps: int, total_steps: int, lr: float, min_lr: float) -> float:
    """Multiplier of `lr` at optimiser step `step`: linear warmup, then half-cycle cosine down to `min_lr`."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return (min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * progress))) / lr


def apply_config_hyperparams(
    opt: torch.optim.Optimizer, schedulers: list[torch.optim.lr_scheduler.LRScheduler], config_groups: list[dict]
) -> None:
    """Give a restored optimiser the hyperparameters of the current config, keeping its state (AdamW moments).

    `optimizer.load_state_dict` restores every param group's `lr`, `initial_lr`, `weight_decay` and `betas`, and
    `LRScheduler.load_state_dict` the old `base_lrs`, while the schedule function is the current config's (it divides
    by the current `optim.lr`): a resumed run with a changed `optim.lr` trained at old lr x new schedule / new lr.
    Here every group takes the freshly built values again and its lr is recomputed by the scheduler at the restored
    step, so the run follows exactly the schedule the current config gives that step (the same float as an
    uninterrupted run when nothing changed).

    Args:
        opt: the optimiser after its state was restored.
        schedulers: the schedulers stepping `opt` (restored too).
        config_groups: per param group, its hyperparameters as the current config built them (no "params").

    Raises:
        ValueError: the optimiser's group count differs from the config's.
    """
    if len(config_groups) != len(opt.param_groups):
        raise ValueError(
            f"the restored optimiser has {len(opt.param_groups)} param groups, the current config builds "
            f"{len(config_groups)}"
        )
    for group, fresh in zip(opt.param_groups, config_groups, strict=True):
        # with a scheduler the lr is its to set (below); without one the built lr is the lr
        group.update({k: v for k, v in fresh.items() if k != "lr" or not schedulers})
    for sched in schedulers:
        sched.base_lrs = [g["initial_lr"] for g in opt.param_groups]
        # re-take the restored step through the scheduler's own update (last_epoch is the number of steps taken), so
        # the lr is computed by the same expression as in an uninterrupted run
        sched.last_epoch -= 1
        sched.step()


def _fmt_lrs(lrs: list) -> str:
    return "[" + ", ".join(f"{float(v):.4g}" for v in lrs) + "]"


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


def finite_per_clip(pred: dict) -> torch.Tensor:
    """(B,) bool: clip b's predictions (every floating (B, ...) tensor of the output dict) are all finite."""
    ok = None
    for v in pred.values():
        if torch.is_tensor(v) and v.is_floating_point() and v.ndim >= 1:
            clip = torch.isfinite(v.detach()).reshape(v.shape[0], -1).all(1)
            ok = clip if ok is None else ok & clip
    if ok is None:
        raise ValueError(f"the network output {sorted(pred)} holds no floating-point tensor to check")
    return ok


def finite_loss_and_clips(loss: torch.Tensor, pred: dict) -> tuple[bool, list[bool]]:
    """Whether the loss is finite, and which clips' predictions are (`finite_per_clip`), in ONE host transfer.

    Each `bool(tensor)` waits for the device to finish the step so far; both answers are stacked into one small
    (1 + B,) device tensor and fetched together, so a training step synchronises once for its finiteness checks.

    Args:
        loss: () the criterion's total.
        pred: the network's output dict (B, ...) tensors.

    Returns:
        (loss finite, per-clip predictions finite: B bools).
    """
    flags = torch.cat([torch.isfinite(loss.detach()).reshape(1), finite_per_clip(pred).to(loss.device)])
    loss_ok, *clip_ok = flags.tolist()
    return bool(loss_ok), [bool(ok) for ok in clip_ok]


def _loggable(value: torch.Tensor | float) -> torch.Tensor | float:
    """A criterion detail as `self.log` takes it without a host read: a () tensor stays on its device (floating, so
    Lightning neither warns about nor converts an int64 pixel count); a Python number (a custom criterion) as is."""
    if torch.is_tensor(value):
        return value if value.is_floating_point() else value.to(torch.float32)
    return float(value)


def _numbers(details: dict) -> dict[str, float]:
    """The details as Python numbers, for an error message (a host read; only on the way to raising)."""
    return {k: float(v) for k, v in details.items()}


def clip_names(batch: dict) -> list[tuple]:
    """(dataset, sequence, first frame) of each clip of a batch, for error messages."""
    return [(m.get("dataset"), m.get("sequence"), (m.get("frames") or [None])[0]) for m in batch.get("meta", [])]


def check_init_report(report) -> None:
    """Raise when an init checkpoint's `LoadReport` shows it does not fit the network.

    Allowed: keys outside the DUSt3R backbone (`dust3r.`: the Spann3R memory modules) missing from a 'dust3r'
    layout file (DUSt3R / MonST3R have none). Anything else missing, and any shape mismatch, means another model
    size or another network, which would train half-initialised.

    Raises:
        ValueError: naming the file and the first offending keys.
    """
    from endo3r.model.checkpoint import BACKBONE_PREFIX

    problems = []
    if report.mismatched:
        shown = ", ".join(f"{k} file {a} vs model {b}" for k, a, b in report.mismatched[:3])
        problems.append(f"{len(report.mismatched)} tensor(s) of another shape ({shown})")
    missing = report.missing
    if report.layout == "dust3r":  # a DUSt3R / MonST3R file: the memory modules are trained from scratch
        missing = [k for k in missing if k.startswith(BACKBONE_PREFIX)]
    if missing:
        problems.append(f"{len(missing)} key(s) of the network missing from it (e.g. {missing[:3]})")
    if problems:
        raise ValueError(
            f"config key init_ckpt: {report.path} ({report.layout} layout) does not fit the network: "
            f"{'; '.join(problems)}; check that `model=` matches the checkpoint's model size"
        )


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

    refused_resume: str | None = None
    """The checkpoint `on_fit_start` refused to resume (non-finite weights), None otherwise: `RunCheckpoint`'s
    messages then do not offer it as the file a rerun resumes from."""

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
            criterion = build_criterion(self.loss_cfg, self.net.cfg.principal_point)
        self.criterion = criterion
        self.init_ckpt = init_ckpt
        self._init_loaded = False  # `endo3r.training.train.run` loads it before the fit (to refuse a misfit early)
        self._val_names = val_names
        self._step_clips: list[tuple] = []  # clips of the batches since the last optimiser step (gradient messages)

    def load_init(self) -> None:
        """Load `init_ckpt` (if set) into the network; a fit started after this does not load it again.

        Raises:
            ValueError: the file does not fit the network: a tensor of another shape (another model size), or keys
                the network has that the file lacks, beyond the memory modules a DUSt3R / MonST3R file has none of.
        """
        if self.init_ckpt:
            from endo3r.model.checkpoint import load_checkpoint, read_checkpoint

            ckpt = read_checkpoint(self.init_ckpt)
            # not the file's convention (as inference takes): this run trains under its own config's, which its
            # criterion fits and its checkpoints record
            report = load_checkpoint(self.net, ckpt, adopt_principal_point=False)
            check_init_report(report)
            if ckpt.principal_point != self.net.cfg.principal_point:
                log.info(
                    "init_ckpt %s: its weights were trained with principal_point=%s; this run trains them with %s "
                    "(its model config)", self.init_ckpt, ckpt.principal_point, self.net.cfg.principal_point,
                )  # fmt: skip
            if report.unexpected:
                log.warning(
                    "init_ckpt %s: %d keys the network does not have were ignored, e.g. %s",
                    self.init_ckpt,
                    len(report.unexpected),
                    report.unexpected[:3],
                )
            bad = nonfinite_tensors(self.net.state_dict())
            if bad:  # here, before the run folder is written: training from it would only save more of it
                raise ValueError(
                    f"config key init_ckpt: {self.init_ckpt}: {len(bad)} weight tensor(s) are non-finite after "
                    f"loading it, e.g. {bad[:3]}; pass another checkpoint"
                )
            log.info("initialised from %s: %s", self.init_ckpt, report.summary())
        self._init_loaded = True

    def on_fit_start(self) -> None:
        # Lightning has restored a resumed run's checkpoint by now (trainer.ckpt_path is only known from here on), so
        # the init file is read for a fresh run only; in-place loading keeps the optimiser's parameter references.
        if not self.trainer.ckpt_path and not self._init_loaded:
            self.load_init()
        # `train.run` refuses a poisoned checkpoint before any write (`check_resume_finite`, the optimiser state
        # too); this is for fits that do not go through it (`trainer.fit(module, ckpt_path=...)`), with its wording.
        # A fresh run's weights are checked by `load_init`, and a random initialisation is finite.
        bad = nonfinite_tensors(self.state_dict()) if self.trainer.ckpt_path else []
        if bad:
            self.refused_resume = self.trainer.ckpt_path
            raise ValueError(
                f"{nonfinite_resume_message(self.trainer.ckpt_path, None, bad)} Move it out of the run folder; "
                f"`{next_command('train')}` with the run's arguments then names the checkpoint a rerun takes"
            )

    def forward(self, rgb: torch.Tensor) -> dict:
        """rgb (B, T, 3, H, W) in [-1, 1] -> the `Endo3R` output dict (append-all training memory)."""
        return self.net(rgb)

    def _agree(self, ok: bool) -> bool:
        """Whether `ok` holds on every rank (the local value on one device).

        One rank raising alone would leave the others blocked in the next collective (the gradient all-reduce,
        sync_dist) until it times out (30 min); agreeing first makes every rank stop at the same step.
        """
        trainer = self._trainer
        if trainer is not None and trainer.world_size > 1:
            return bool(trainer.strategy.reduce_boolean_decision(ok, all=True))
        return ok

    def _where(self) -> str:
        trainer = self._trainer
        return f"global step {trainer.global_step}" if trainer is not None else "outside a trainer"

    def _loss(self, batch: dict) -> tuple[dict, torch.Tensor, dict[str, torch.Tensor]]:
        pred = self.net(batch["rgb"])
        loss, details = self.criterion(pred, batch)
        # The loss terms mask non-finite predicted pixels out, so a network whose output is NaN everywhere scores a
        # finite 0 with zero gradients: the predictions are checked themselves, not only the loss.
        loss_ok, clip_ok = finite_loss_and_clips(loss, pred)
        pred_ok = all(clip_ok)
        everywhere = self._agree(loss_ok and pred_ok)
        clips = clip_names(batch)
        if not pred_ok:
            keys = [k for k, v in pred.items() if torch.is_tensor(v) and v.is_floating_point()]
            bad = [c for c, ok in zip(clips, clip_ok, strict=True) if not ok]
            weights = nonfinite_tensors(self.net.state_dict())
            why = f"; non-finite weights, e.g. {weights[:3]}" if weights else " (the weights are finite)"
            raise FloatingPointError(
                f"non-finite predictions ({', '.join(keys)}) at {self._where()} on clips {bad} of {clips}{why}"
            )
        if not loss_ok:
            raise FloatingPointError(
                f"non-finite loss {loss.item()} (terms {_numbers(details)}) at {self._where()} on clips {clips}"
            )
        if not everywhere:
            raise FloatingPointError(
                f"another rank had a non-finite loss at {self._where()} (or non-finite predictions)"
            )
        return pred, loss, details

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        _, loss, details = self._loss(batch)
        self._step_clips.extend(clip_names(batch))
        bs = batch["rgb"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        for k, v in details.items():
            if k != "loss":  # the valid-pixel counts (`<term>/n`) too: a term with no pixels teaches nothing
                self.log(f"train/{k}", _loggable(v), batch_size=bs)
        return loss

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        """Stop before a non-finite gradient reaches the weights (it would make them NaN, for good).

        A hook rather than `clip_grad_norm_(error_if_nonfinite=True)`: Lightning's clipping path calls
        `clip_grad_norm_` without that flag and is off with `trainer.gradient_clip_val=0`, while this hook runs
        for every optimiser step, after the gradients are unscaled and before clipping. Under fp16 mixed precision
        (a GradScaler) a non-finite gradient is the scaler's normal signal to skip the step and lower its scale,
        so the check is left to it there; 32-true and bf16-mixed have no scaler and must raise.
        """
        clips, self._step_clips = self._step_clips, []
        if getattr(self.trainer.precision_plugin, "scaler", None) is not None:
            return
        grads = {n: p.grad for n, p in self.net.named_parameters() if p.grad is not None}
        # one fused norm: a non-finite entry makes it non-finite; only then look for the tensors
        ok = not grads or bool(torch.isfinite(torch.nn.utils.get_total_norm(list(grads.values()))))
        bad = [] if ok else nonfinite_tensors(grads)
        ok = not bad  # a norm that overflowed on finite gradients is no reason to stop
        if not self._agree(ok):
            what = f"in {len(bad)} parameter(s), e.g. {bad[:3]}" if bad else "on another rank"
            raise FloatingPointError(
                f"non-finite gradient at {self._where()} {what} (the weights are unchanged; clips {clips})"
            )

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
                self.log(f"val/{name}/{k}", _loggable(v), **opts)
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
        # A plain function (not a callable object) keeps the scheduler's state_dict free of pickled objects, and
        # LambdaLR saves no lambda of that kind: a resumed run's schedule is this config's.
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: lr_factor(step, o.warmup_steps, total, o.lr, o.min_lr)
        )
        # What this config makes of every group (base lr with any per-group multiplier, weight decay, betas); a resume
        # overwrites them with the checkpoint's, and `on_train_start` puts them back (see `apply_config_hyperparams`).
        self._config_groups = [{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups]
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}

    def on_train_start(self) -> None:
        # Lightning restores the optimiser and scheduler states after `on_fit_start` and before this hook.
        if self.trainer.ckpt_path:
            (opt,) = self.trainer.optimizers  # configure_optimizers builds one
            scheds = [c.scheduler for c in self.trainer.lr_scheduler_configs if c.scheduler.optimizer is opt]
            before = [g["lr"] for g in opt.param_groups]
            apply_config_hyperparams(opt, scheds, self._config_groups)
            after = [g["lr"] for g in opt.param_groups]
            if before != after:
                log.info(
                    "resumed at step %d with the schedule of the current optim config: lr %s (the checkpoint's "
                    "schedule gave %s); AdamW moments kept",
                    self.trainer.global_step, _fmt_lrs(after), _fmt_lrs(before),
                )  # fmt: skip
