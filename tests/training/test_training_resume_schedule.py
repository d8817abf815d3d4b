"""A run stopped mid-way and launched again continues the learning-rate schedule where it stopped; `null` loss
weights skip a term as documented."""

from __future__ import annotations

import logging

import lightning as L
import pytest
from _train_shards import tiny_overrides

from endo3r.geometry.camera import PIXEL_CENTRE
from endo3r.losses import Criterion
from endo3r.training.module import lr_factor
from endo3r.training.train import compose, run

SCHEDULE = ["trainer.max_steps=6", "optim.warmup_steps=2", "optim.lr=1e-3", "optim.min_lr=1e-5"]


class _Crash(RuntimeError):
    pass


class _LearningRates(L.Callback):
    """The first param group's learning rate at each optimiser step; raises after step `stop_at`."""

    def __init__(self, stop_at: int | None = None):
        self.lrs: dict[int, float] = {}
        self.stop_at = stop_at

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.lrs[trainer.global_step] = trainer.optimizers[0].param_groups[0]["lr"]

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if self.stop_at is not None and trainer.global_step == self.stop_at:
            raise _Crash(f"stopped after step {self.stop_at}")


@pytest.mark.filterwarnings("ignore")
def test_a_stopped_run_resumes_the_schedule_not_restarts_it(shards, tmp_path, caplog):
    caplog.set_level(logging.ERROR)
    cfg = compose(tiny_overrides(shards, tmp_path / "run", *SCHEDULE))
    first = _LearningRates(stop_at=3)
    with pytest.raises(_Crash):
        run(cfg, callbacks=[first])
    assert sorted(first.lrs) == [0, 1, 2]
    second = _LearningRates()
    trainer = run(compose(tiny_overrides(shards, tmp_path / "run", *SCHEDULE)), callbacks=[second])
    assert trainer.global_step == 6
    assert min(second.lrs) == 3, "the relaunch must start at the step the first launch stopped at"
    lrs = {**first.lrs, **second.lrs}
    o = cfg.optim
    # the schedule's analytic value at every step: warmup 0.5, 1.0 of lr, then the cosine down to min_lr
    expected = {s: o.lr * lr_factor(s, o.warmup_steps, 6, o.lr, o.min_lr) for s in range(6)}
    assert sorted(lrs) == list(range(6))
    for s in range(6):
        assert lrs[s] == pytest.approx(expected[s], rel=1e-9), f"step {s}"
    assert lrs[0] == pytest.approx(0.5e-3) and lrs[1] == pytest.approx(1e-3)


def test_null_loss_weight_skips_the_term():
    cfg = compose(["loss.weights.flow=null"])
    assert cfg.loss.weights["flow"] is None
    crit = Criterion(cfg.loss.weights, **cfg.loss.options, principal_point=PIXEL_CENTRE)
    assert "flow" not in crit.active_terms() and "depth" in crit.active_terms()
