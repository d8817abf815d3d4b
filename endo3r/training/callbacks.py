"""Training callbacks."""

from __future__ import annotations

import logging
import os
import shutil
import time
from weakref import proxy

import lightning as L
import torch
from lightning.fabric.utilities.cloud_io import _is_local_file_protocol
from lightning.pytorch.callbacks import ModelCheckpoint

from endo3r.model.checkpoint import nonfinite_tensors

log = logging.getLogger(__name__)


class EpochSeed(L.Callback):
    """Hands the epoch to the DataModule before each training epoch, so the mix draws differ between epochs.

    Lightning calls `set_epoch` only on samplers, and an IterableDataset loader has none; the hook runs before the
    epoch's loader iterator (and its workers) starts, so the workers copy the new seed. A DataModule with a
    `stream_position` (`Endo3RDataModule`) counts its epochs itself, from the batches trained; any other gets
    Lightning's epoch.
    """

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        dm = trainer.datamodule
        if dm is None or not hasattr(dm, "set_epoch"):
            return
        if hasattr(dm, "stream_position"):
            dm.set_epoch(*dm.stream_position())
        else:
            dm.set_epoch(trainer.current_epoch)


class ProgressLog(L.Callback):
    """Logs `step, train/loss, lr, steps/s` every `every` optimiser steps through `logging`.

    Lightning's CSV logger flushes only every 100 steps and its progress bar is off in a log (`train._shows_bar`),
    so without this
    a CPU run shows nothing for minutes; the lines also give the learning curve in the job's own log.

    Args:
        every: optimiser steps between lines (<= 0 disables it).
    """

    def __init__(self, every: int = 50):
        self.every = int(every)
        self._t0: float | None = None
        self._step0 = 0
        self._last = -1  # with gradient accumulation several batches end on the same optimiser step

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._t0, self._step0 = time.perf_counter(), trainer.global_step

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if self.every <= 0 or step == 0 or step % self.every or step == self._last or not trainer.is_global_zero:
            return
        self._last = step
        loss = trainer.callback_metrics.get("train/loss")
        lrs = [g["lr"] for opt in trainer.optimizers for g in opt.param_groups[:1]]
        rate = (step - self._step0) / max(time.perf_counter() - (self._t0 or time.perf_counter()), 1e-9)
        log.info(
            "step %d/%d  train/loss %s  lr %s  %.2f steps/s",
            step,
            trainer.max_steps,
            f"{float(loss):.4f}" if loss is not None else "n/a",
            f"{lrs[0]:.3g}" if lrs else "n/a",
            rate,
        )


PARTIAL_SUFFIX = ".partial"
"""Suffix of the name a checkpoint is written under before it is renamed to its own: not `*.ckpt`, so that
`resume_checkpoint` never takes a file a kill cut short for a checkpoint."""
STALE_PARTIAL_S = 60.0
"""Seconds since its last change after which a `*.ckpt.partial` counts as left by a killed save (`RunCheckpoint`
removes those when a fit starts). A save in progress changes its file all the time; the margin keeps the sweep off
the file of another launch writing into the same folder at that moment."""


def checkpoint_nonfinite(checkpoint: dict) -> list[str]:
    """Names of the tensors holding a NaN or inf in a Lightning checkpoint dict (a file's, or `live_state`'s).

    Looked at: the weights (`state_dict`, under their names there) and every floating-point tensor of the optimiser
    states, named after their place in the file (`optimizer_states[0].state[12].exp_avg_sq`). Finite weights with
    a NaN AdamW moment turn NaN at the first step after a resume; an inf second moment freezes its weights for good.
    """
    tensors = {k: v for k, v in (checkpoint.get("state_dict") or {}).items() if torch.is_tensor(v)}
    for i, opt in enumerate(checkpoint.get("optimizer_states") or []):
        for param, values in (opt.get("state") or {}).items():
            for key, v in values.items():
                if torch.is_tensor(v):
                    tensors[f"optimizer_states[{i}].state[{param}].{key}"] = v
    return nonfinite_tensors(tensors)


def weights_among(bad: list[str]) -> bool:
    """Whether `checkpoint_nonfinite` names `bad` include a weight (not only optimiser state)."""
    return any(not name.startswith("optimizer_states[") for name in bad)


def nonfinite_resume_message(path, step: int | None, bad: list[str]) -> str:
    """The head of every refusal to resume `path` (saved at `step`, None when not known) for the non-finite
    tensors `bad` (`checkpoint_nonfinite` names): `train.resume_refusal`'s, and the module's at fit start."""
    parts = "weights" if weights_among(bad) else "optimiser state (its weights are finite)"
    at = f" (step {step})" if step is not None else ""
    return (
        f"cannot resume {path}{at}: {len(bad)} tensor(s) of its {parts} hold NaN or inf (e.g. {', '.join(bad[:3])}), "
        "so the resumed run would fail or freeze those weights at every rerun: training had diverged by that step."
    )


def live_state(trainer: L.Trainer, pl_module: L.LightningModule, weights_only: bool = False) -> dict:
    """What a save would write of the weights and optimiser states, as `checkpoint_nonfinite` takes it: references
    to the training tensors (no copy). `weights_only`: the weights alone, what a `save_weights_only` file holds."""
    optimizers = [] if weights_only else [o.state_dict() for o in trainer.optimizers]
    return {"state_dict": pl_module.state_dict(), "optimizer_states": optimizers}


class RunCheckpoint(ModelCheckpoint):
    """`ModelCheckpoint` whose every file is written under a temporary name in its folder and renamed into place,
    whose last.ckpt always holds the step training ended at, which never writes NaN or inf weights or optimiser
    state, and which writes only last.ckpt on an exception (no `epoch=...` copy piles up).

    A periodic `epoch=E-step=S.ckpt`, last.ckpt and the end-of-training and exception saves are written as
    `<name>.partial` and renamed by rank 0 (see `_save_checkpoint`), so a kill or a full disk during a write of up
    to GBs leaves the previous file whole and no cut-short `*.ckpt` for `resume_checkpoint` to pick; a failed
    write's temporary is removed. `save_last="link"` builds its link (or the copy it falls back to) the same way.
    The folder must be local (a rename), and a checkpoint a single file (not a sharded strategy's folder). When a
    fit starts, rank 0 removes the `*.ckpt.partial` files a killed save left in the folder (`sweep_partials`).

    Every save first checks what the file will hold (`checkpoint_nonfinite`): the weights, and the optimiser state
    unless `save_weights_only`. A non-finite tensor stops the run with a FloatingPointError and nothing is written,
    so the newest checkpoint on disk, which a rerun resumes from, stays one that can train (a NaN AdamW moment beside
    finite weights would make every rerun fail at its first step; an inf one freezes its weights without a word).
    Once a save is refused the exception's save is skipped too: the refusal is agreed across ranks, and a rank whose
    own state is finite must not start a save's collective the others never join.

    Lightning writes last.ckpt at the end of training only when the launch saved nothing before, so a run whose
    `max_steps` is not a multiple of `every_n_train_steps` kept the last periodic step: the final steps were lost
    and a rerun trained them again. Checkpoints keep ModelCheckpoint's state key, so runs saved before resume alike.
    """

    _refused_step: int | None = None
    """The step whose save `_save_checkpoint` refused (every rank sets it together), None before any refusal."""

    @property
    def state_key(self) -> str:
        return super().state_key.replace(type(self).__qualname__, ModelCheckpoint.__qualname__, 1)

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if self.dirpath is not None and not _is_local_file_protocol(self.dirpath):
            raise ValueError(
                f"RunCheckpoint dirpath={self.dirpath}: expected a local folder (each checkpoint is renamed into "
                "place there after its write)"
            )
        if stage == "fit" and trainer.is_global_zero and self.dirpath is not None:
            sweep_partials(self.dirpath)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_train_end(trainer, pl_module)
        # _last_global_step_saved: the base class's own bookkeeping of what it saved
        if self.save_last and trainer.global_step > 0 and self._last_global_step_saved != trainer.global_step:
            self._save_last_here(trainer)

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        # The checkpoint saved on an exception becomes last.ckpt, the file a rerun resumes from: with non-finite
        # weights or optimiser state the rerun would fail again, and the newest good checkpoint is the one before.
        # A refused save is this exception (or led to it) on every rank: a rank whose own state is finite (the bad
        # one was another's) would otherwise start `_save_checkpoint`'s collective alone and hang. Else checked on
        # this rank alone: `_save_checkpoint`'s check agrees across ranks, which an exception raised on one rank
        # only cannot.
        if self._refused_step == trainer.global_step:
            log.error(
                "no checkpoint saved on %s: the save of step %d was refused for NaN or inf (see the error); %s",
                type(exception).__name__, trainer.global_step, self._rerun_note(trainer),
            )  # fmt: skip
            return
        bad = checkpoint_nonfinite(live_state(trainer, pl_module, self.save_weights_only))
        if bad:
            log.error(
                "no checkpoint saved on %s: %d tensor(s) of the weights and optimiser state are NaN or inf (e.g. "
                "%s); %s",
                type(exception).__name__, len(bad), bad[:3], self._rerun_note(trainer),
            )  # fmt: skip
            return
        if not self.save_last:
            super().on_exception(trainer, pl_module, exception)
            return
        if not self._should_save_on_exception(trainer):  # this step is saved already
            return
        # Lightning saves this step twice, as `epoch=E-step=S.ckpt` and as last.ckpt, and never rotates the first:
        # each interrupt would leave one more file with the optimiser state (GBs for ViT-L). last.ckpt alone is
        # what a rerun resumes from (the newest step; ties go to it).
        path = self._save_last_here(trainer)
        if trainer.is_global_zero:
            log.info("%s: saved step %d to %s", type(exception).__name__, trainer.global_step, path)

    def _save_last_here(self, trainer: L.Trainer) -> str:
        """Write this step to last.ckpt itself. Lightning's `_save_last_checkpoint` would, with save_last="link",
        link last.ckpt to the newest file saved, an older step here. Returns last.ckpt's path."""
        path = self.format_checkpoint_name(self._monitor_candidates(trainer), self.CHECKPOINT_NAME_LAST)
        # set before the save, as the base class does: the callback's state in the file names it
        previous, self.last_model_path = self.last_model_path, path
        self._save_checkpoint(trainer, path)
        if previous and self._should_remove_checkpoint(trainer, previous, path):
            self._remove_checkpoint(trainer, previous)
        return path

    def _rerun_note(self, trainer: L.Trainer) -> str:
        """Which checkpoint a rerun resumes from, for the messages of a save refused: the newest this launch
        wrote (`_save_checkpoint` checked it), else the one it resumed from (checked by `train.run` and by
        `Endo3RLitModule.on_fit_start`), unless that check refused it (the module's `refused_resume`)."""
        if self._last_checkpoint_saved:  # the base class's bookkeeping, set by `_save_checkpoint` only
            return (
                f"a rerun resumes from {self._last_checkpoint_saved} (step {self._last_global_step_saved}), the "
                "newest checkpoint saved before"
            )
        if trainer.ckpt_path and getattr(trainer.lightning_module, "refused_resume", None) == trainer.ckpt_path:
            return (
                f"{trainer.ckpt_path}, the checkpoint this launch resumed from, was refused for NaN or inf "
                "(see the error): a rerun takes it again unless it is moved out of the run folder"
            )
        if trainer.ckpt_path:
            return f"a rerun resumes from {trainer.ckpt_path}, the checkpoint this launch resumed from"
        return "no checkpoint was saved before, so a rerun starts the run over"

    def _save_checkpoint(self, trainer: L.Trainer, filepath: str) -> None:
        # Every save of the base class (periodic, top-k, last) and of this class comes through here.
        bad = checkpoint_nonfinite(live_state(trainer, trainer.lightning_module, self.save_weights_only))
        # every rank saves (rank 0 writes): all must stop, or the others would wait in the write's barrier
        if not trainer.strategy.reduce_boolean_decision(not bad, all=True):
            self._refused_step = trainer.global_step
            what = f"{len(bad)} tensor(s), e.g. {bad[:3]}" if bad else "on another rank"
            raise FloatingPointError(
                f"not saving step {trainer.global_step} to {filepath}: the weights or optimiser state hold NaN or inf "
                f"({what}); {self._rerun_note(trainer)}. Training diverged by this step: if the rerun does again, "
                "lower optim.lr or keep trainer.gradient_clip_val > 0"
            )
        partial = filepath + PARTIAL_SUFFIX
        try:
            trainer.save_checkpoint(partial, self.save_weights_only)  # every rank; rank 0 writes, then all wait
        except BaseException:
            if trainer.is_global_zero:  # a full disk: free what the write took
                _remove_file(partial)
            raise
        if trainer.is_global_zero:
            os.replace(partial, filepath)
        trainer.strategy.barrier()  # no rank goes on before the file is under its name
        # the base class's bookkeeping of what it saved
        self._last_global_step_saved = trainer.global_step
        self._last_checkpoint_saved = filepath
        if trainer.is_global_zero:
            for logger in trainer.loggers:
                logger.after_save_checkpoint(proxy(self))

    @staticmethod
    def _link_checkpoint(trainer: L.Trainer, filepath: str, linkpath: str) -> None:
        # Lightning removes last.ckpt before it links (a kill in between leaves none) and its copy fallback writes
        # last.ckpt in place; a link or copy made beside it and renamed over it replaces it in one step.
        if trainer.is_global_zero and os.path.abspath(filepath) != os.path.abspath(linkpath):
            partial = linkpath + PARTIAL_SUFFIX
            _remove_file(partial)  # os.symlink does not overwrite: a kill may have left one
            try:
                try:
                    os.symlink(os.path.relpath(filepath, os.path.dirname(linkpath)), partial)
                except OSError:  # no symbolic links here (Windows without the right): a copy, as Lightning does
                    shutil.copy(filepath, partial)
            except BaseException:
                _remove_file(partial)
                raise
            os.replace(partial, linkpath)
        trainer.strategy.barrier()


def sweep_partials(folder: str | os.PathLike) -> list[str]:
    """Remove the `*.ckpt.partial` files (or links) of `folder` unchanged for `STALE_PARTIAL_S`: a save killed
    mid-write (SIGKILL, a node lost) leaves one, up to GBs, that no later save of another step overwrites.

    Only this folder and only those names (`RunCheckpoint` writes no other temporaries); each removal is logged.

    Returns:
        The names removed.
    """
    if not os.path.isdir(folder):
        return []
    removed = []
    now = time.time()
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        if not entry.name.endswith(".ckpt" + PARTIAL_SUFFIX) or entry.is_dir(follow_symlinks=False):
            continue
        st = entry.stat(follow_symlinks=False)
        if now - st.st_mtime < STALE_PARTIAL_S:  # being written, by a launch beside this one
            continue
        _remove_file(entry.path)
        removed.append(entry.name)
        log.warning(
            "removed %s (%d bytes), a checkpoint write cut short by a kill (last changed %s)",
            entry.path, st.st_size, time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(st.st_mtime)),
        )  # fmt: skip
    return removed


def _remove_file(path: str) -> None:
    """Remove a file or symbolic link if there is one."""
    if os.path.islink(path) or os.path.isfile(path):
        os.remove(path)
