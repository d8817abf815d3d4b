"""A run resumed with new `optim` values trains on the schedule of the new values from the restored step on.

Lightning restores the optimiser's param groups (lr, initial_lr, weight decay) and the scheduler's `base_lrs` from
the checkpoint; before the fix a resume with `optim.lr` lowered 5x trained at old lr x new schedule / new lr.
"""

from __future__ import annotations

import logging
import math
import shutil
import warnings

import lightning as L
import pytest
import torch
from _train_shards import tiny_overrides

from endo3r.training.module import apply_config_hyperparams
from endo3r.training.train import compose, resume_checkpoint, run

TOTAL, STOP = 7, 3
OLD = {"lr": 1e-3, "min_lr": 1e-5, "warmup_steps": 2, "weight_decay": 0.05}
NEW = {"lr": 2e-4, "min_lr": 2e-6, "warmup_steps": 5, "weight_decay": 0.01}


def _cfg(shards, run_dir, optim: dict):
    return compose(
        tiny_overrides(
            shards,
            run_dir,
            f"trainer.max_steps={TOTAL}",
            # no validation and no periodic checkpoint: the stop saves its step (save_on_exception), and the lr
            # does not depend on either
            "trainer.val_check_interval=1000",
            "trainer.checkpoint_every_n_steps=1000",
            *(f"optim.{k}={v}" for k, v in optim.items()),
        )
    )


def expected_lr(step: int, lr: float, min_lr: float, warmup_steps: int, total: int) -> float:
    """The documented schedule (OptimConfig): linear warmup 0 -> lr over warmup_steps (step s trains at
    lr (s+1)/warmup), then a half-cycle cosine from lr to min_lr over the remaining steps."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    progress = (step - warmup_steps) / (total - warmup_steps)
    return min_lr + (lr - min_lr) * 0.5 * (1 + math.cos(math.pi * progress))


class _Crash(RuntimeError):
    pass


class _Record(L.Callback):
    """Every param group's lr and weight decay at each optimiser step, the AdamW state at train start; raises after
    step `stop_at`."""

    def __init__(self, stop_at: int | None = None):
        self.lrs: dict[int, list[float]] = {}
        self.weight_decays: dict[int, list[float]] = {}
        self.start_state: dict | None = None
        self.stop_at = stop_at

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        groups = trainer.optimizers[0].param_groups
        self.lrs[trainer.global_step] = [g["lr"] for g in groups]
        self.weight_decays[trainer.global_step] = [g["weight_decay"] for g in groups]
        if self.start_state is None:
            state = trainer.optimizers[0].state_dict()["state"]
            self.start_state = {i: {k: v.clone() for k, v in s.items()} for i, s in state.items()}

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if self.stop_at is not None and trainer.global_step == self.stop_at:
            raise _Crash(f"stopped after step {self.stop_at}")


@pytest.fixture(scope="module")
def resumed(shards, tmp_path_factory):
    """An uninterrupted run, and a run stopped at STOP then resumed with the same / the NEW optim values."""
    base = tmp_path_factory.mktemp("resume_new_lr")
    logging.getLogger("lightning").setLevel(logging.ERROR)
    straight = _Record()
    run(_cfg(shards, base / "straight", OLD), callbacks=[straight])
    first = _Record(stop_at=STOP)
    with pytest.raises(_Crash):
        run(_cfg(shards, base / "same", OLD), callbacks=[first])
    shutil.copytree(base / "same", base / "new")
    restored_path, restored_step = resume_checkpoint(base / "new", announce=False)
    assert restored_step == STOP
    restored = torch.load(restored_path, map_location="cpu", weights_only=True)
    same = _Record()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run(_cfg(shards, base / "same", OLD), callbacks=[same])
    new = _Record()
    run(_cfg(shards, base / "new", NEW), callbacks=[new])
    final = torch.load(base / "new" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    warned = [str(w.message) for w in caught]
    return {
        "straight": straight, "first": first, "same": same, "new": new, "restored": restored, "final": final,
        "resume_warnings": warned,
    }  # fmt: skip


def test_a_resume_does_not_warn_that_its_checkpoint_folder_is_not_empty(resumed):
    # the folder holds the checkpoint being resumed: Lightning's "exists and is not empty" is noise there
    assert not [w for w in resumed["resume_warnings"] if "exists and is not empty" in w]
    assert not [w for w in resumed["resume_warnings"] if "LeafSpec" in w]  # Lightning's own deprecated torch call


@pytest.mark.filterwarnings("ignore")
def test_resume_with_new_optim_values_follows_the_new_schedule(resumed):
    new = resumed["new"]
    assert sorted(new.lrs) == list(range(STOP, TOTAL)), "the resume must start at the step the first launch stopped"
    for step, lrs in new.lrs.items():
        want = expected_lr(step, NEW["lr"], NEW["min_lr"], NEW["warmup_steps"], TOTAL)
        assert len(lrs) == 2, "decay and no-decay groups"
        for g, lr in enumerate(lrs):
            assert lr == pytest.approx(want, rel=1e-12), f"step {step} group {g}: {lr} vs the new schedule's {want}"
        assert lr <= NEW["lr"] * (1 + 1e-12)
        # the new weight decay reached the decay group; the no-decay group stays at 0
        assert new.weight_decays[step] == [NEW["weight_decay"], 0.0]
    # the new warmup shape: step 3 and 4 are still warming up (4/5, 5/5 of the new lr)
    assert new.lrs[3][0] == pytest.approx(0.8 * NEW["lr"]) and new.lrs[4][0] == pytest.approx(NEW["lr"])
    # and the first launch trained on the old schedule, as the old config said
    for step, lrs in resumed["first"].lrs.items():
        assert lrs[0] == pytest.approx(expected_lr(step, OLD["lr"], OLD["min_lr"], OLD["warmup_steps"], TOTAL))


@pytest.mark.filterwarnings("ignore")
def test_resume_keeps_the_restored_adamw_moments(resumed):
    state = resumed["new"].start_state
    saved_state = resumed["restored"]["optimizer_states"][0]["state"]
    assert state and set(state) == set(saved_state)
    for i, s in saved_state.items():
        assert float(state[i]["step"]) == STOP
        assert torch.equal(state[i]["exp_avg"], s["exp_avg"]) and torch.equal(state[i]["exp_avg_sq"], s["exp_avg_sq"])
    assert any(bool(s["exp_avg"].abs().sum() > 0) for s in saved_state.values())


@pytest.mark.filterwarnings("ignore")
def test_resume_with_unchanged_values_matches_an_uninterrupted_run_exactly(resumed):
    straight, first, same = resumed["straight"], resumed["first"], resumed["same"]
    assert sorted(same.lrs) == list(range(STOP, TOTAL))
    merged = {**first.lrs, **same.lrs}
    assert merged == straight.lrs  # float equality, every group, every step


@pytest.mark.filterwarnings("ignore")
def test_the_next_resume_keeps_the_new_values(resumed):
    """The checkpoint written after the resume carries the new base lr, so a later resume is consistent too."""
    final = resumed["final"]
    sched = final["lr_schedulers"][0]
    assert sched["base_lrs"] == [NEW["lr"], NEW["lr"]]
    assert [g["initial_lr"] for g in final["optimizer_states"][0]["param_groups"]] == [NEW["lr"], NEW["lr"]]


def test_apply_config_hyperparams_keeps_group_lr_multipliers():
    """Groups with their own lr (e.g. a backbone at a tenth of the heads) keep that ratio on the new schedule."""
    w1, w2 = torch.nn.Parameter(torch.ones(2)), torch.nn.Parameter(torch.ones(2))

    def build(lr):
        opt = torch.optim.AdamW([{"params": [w1], "lr": lr / 10}, {"params": [w2]}], lr=lr)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (s + 1))
        return opt, sched

    old_opt, old_sched = build(1e-3)
    for _ in range(3):
        w1.grad, w2.grad = torch.ones(2), torch.ones(2)
        old_opt.step()
        old_sched.step()
    opt, sched = build(1e-4)
    fresh = [{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups]
    opt.load_state_dict(old_opt.state_dict())
    sched.load_state_dict(old_sched.state_dict())
    assert sched.base_lrs == [1e-4, 1e-3]  # what Lightning's restore leaves: the old values
    apply_config_hyperparams(opt, [sched], fresh)
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([1e-5 / 4, 1e-4 / 4], rel=1e-12)
    assert sched.get_last_lr() == [g["lr"] for g in opt.param_groups]
    assert float(opt.state[w1]["step"]) == 3  # the moments are the restored ones
    with pytest.raises(ValueError, match="2 param groups.*1"):
        apply_config_hyperparams(opt, [sched], fresh[:1])
