"""The training guards a run relies on: a gradient norm that overflows on finite gradients does not stop training
while a NaN gradient does, no checkpoint is saved on an exception with non-finite weights, last.ckpt is written at
the step training ended, the progress log writes one line per optimiser step under gradient accumulation, and the
learning-rate schedule stays at min_lr past its last step. Each keeps a run from stopping for nothing, resuming
from broken or stale weights, or logging a curve that is not the one it trained."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import pytest
import torch

from endo3r.model.config import load_model_config
from endo3r.training.callbacks import ProgressLog, RunCheckpoint
from endo3r.training.module import Endo3RLitModule, lr_factor


def _module():
    torch.manual_seed(0)
    return Endo3RLitModule(load_model_config("tiny").to_dict(), {}, {"warmup_steps": 0})


def _attach(module):
    module._trainer = SimpleNamespace(precision_plugin=SimpleNamespace(scaler=None), world_size=1, global_step=7)
    return module


def test_a_gradient_norm_that_overflows_on_finite_gradients_does_not_stop_training():
    """The fused total norm of large but finite gradients can overflow to inf in float32; that is no NaN about to
    reach the weights (clipping rescales it), so the hook must not raise FloatingPointError then."""
    m = _attach(_module())
    params = [p for p in m.net.parameters() if p.requires_grad][:2]
    for p in m.net.parameters():
        p.grad = None
    for p in params:
        p.grad = torch.zeros_like(p)
        p.grad.view(-1)[0] = 3.0e38  # finite, but sqrt(sum of squares) over both overflows float32
    assert not torch.isfinite(torch.nn.utils.get_total_norm([p.grad for p in params]))
    m.on_before_optimizer_step(None)  # must not raise


def test_a_nan_gradient_still_stops_training():
    m = _attach(_module())
    p = next(p for p in m.net.parameters() if p.requires_grad)
    p.grad = torch.full_like(p, float("nan"))
    with pytest.raises(FloatingPointError, match="non-finite gradient at global step 7"):
        m.on_before_optimizer_step(None)


def test_no_checkpoint_is_saved_on_an_exception_with_non_finite_weights(tmp_path, monkeypatch):
    """The checkpoint saved on an exception becomes last.ckpt, which a rerun resumes from: with NaN weights the
    rerun would fail at once, so none is saved and the rerun resumes from the newest good one."""
    m = _module()
    with torch.no_grad():
        next(iter(m.net.parameters())).fill_(float("nan"))
    saved = []
    cb = RunCheckpoint(dirpath=str(tmp_path), save_last=True, save_on_exception=True)
    monkeypatch.setattr(cb, "_save_last_here", lambda trainer: saved.append(True))
    # what deciding to save reads
    trainer = SimpleNamespace(
        fast_dev_run=False, sanity_checking=False, global_step=3, is_global_zero=True, optimizers=[], ckpt_path=None
    )
    cb.on_exception(trainer, m, FloatingPointError("nan"))
    assert saved == []
    with torch.no_grad():
        for p in m.net.parameters():
            p.nan_to_num_(0.0)
    cb.on_exception(trainer, m, KeyboardInterrupt())
    assert saved == [True]


def test_last_ckpt_is_saved_at_the_step_training_ended(tmp_path, monkeypatch):
    """With max_steps not a multiple of checkpoint_every_n_steps the last periodic save is before the end: the
    end of training must write last.ckpt at the final step (else a rerun trains those steps again), and only then."""
    monkeypatch.setattr("lightning.pytorch.callbacks.ModelCheckpoint.on_train_end", lambda self, *a, **k: None)
    cb = RunCheckpoint(dirpath=str(tmp_path), save_last=True, every_n_train_steps=4)
    saves = []
    monkeypatch.setattr(cb, "_save_last_here", lambda trainer: saves.append(trainer.global_step))
    cb._last_global_step_saved = 4
    cb.on_train_end(SimpleNamespace(global_step=6), None)
    assert saves == [6]
    cb._last_global_step_saved = 6
    cb.on_train_end(SimpleNamespace(global_step=6), None)
    assert saves == [6]


def test_progress_log_writes_one_line_per_optimiser_step_under_accumulation(caplog):
    """With accumulate_grad_batches > 1 several batches end on the same optimiser step: the job log must get one
    `step N/M` line per step, not one per batch (the learning curve in the log would repeat every point)."""
    cb = ProgressLog(every=2)
    opt = SimpleNamespace(param_groups=[{"lr": 1e-4}])
    trainer = SimpleNamespace(global_step=0, max_steps=10, callback_metrics={}, optimizers=[opt], is_global_zero=True)
    cb.on_train_start(trainer, None)
    caplog.set_level(logging.INFO, logger="endo3r.training.callbacks")
    for step in (1, 1, 2, 2, 2, 3, 3, 4, 4):  # 2-3 batches per optimiser step
        trainer.global_step = step
        cb.on_train_batch_end(trainer, None, None, None, 0)
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("step ")]
    assert [ln.split()[1] for ln in lines] == ["2/10", "4/10"], lines


def test_the_schedule_stays_at_min_lr_past_its_last_step():
    """lr_factor is a half-cycle cosine down to min_lr: past total_steps it must stay at min_lr (an unclamped
    cosine climbs back towards lr), whatever step the scheduler is asked about."""
    lr, min_lr = 1e-4, 1e-6
    end = lr_factor(100, 10, 100, lr, min_lr)
    assert end == pytest.approx(min_lr / lr)
    for step in (101, 150, 190):
        assert lr_factor(step, 10, 100, lr, min_lr) == pytest.approx(min_lr / lr)
