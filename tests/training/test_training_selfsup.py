"""GT-free fine-tuning (L_Dflow + L_dep, L_conf weight 0) of the shipped demo weights must not destroy geometry.

Starting from `endo3r/assets/demo_tiny.pth`, a few optimiser steps on one fixed batch of real pack shards (DIS flow,
SGBM pseudo-depth) with the exp=selfsup_demo recipe's loss weights, lr and warmup must not worsen L_conf's
scale-normalised pointmap distance to GT over every frame of the clip, and must keep the frame-0 median-scaled depth
AbsRel within 1.5x of the measured start (it drifts; see the assertions and bench/results/selfsup_demo.json). A
self-supervised term with a degenerate minimum (one that collapses depth or rewards pointmaps behind the camera) fails
this within a few steps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from _train_shards import first_clips
from omegaconf import OmegaConf

from endo3r.demo import demo_weights_path
from endo3r.geometry.camera import PIXEL_CENTRE
from endo3r.losses import Criterion
from endo3r.model.config import load_model_config
from endo3r.training.module import Endo3RLitModule, frame0_depth_metrics, lr_factor, param_groups

REPO = Path(__file__).resolve().parents[2]
STEPS = 6


@torch.no_grad()
def _quality(module: Endo3RLitModule, batch: dict) -> tuple[float, float]:
    """(mean frame-0 AbsRel after a median scale, L_conf's pointmap distance `conf/regr`) in eval mode."""
    module.eval()
    pred = module.net(batch["rgb"])
    abs_rel = float(np.mean([m["abs_rel"] for m in frame0_depth_metrics(pred, batch)]))
    _, d = Criterion({"flow": 0.0, "depth": 0.0, "conf": 1.0}, principal_point=PIXEL_CENTRE)(pred, batch)
    module.train()
    return abs_rel, float(d["conf/regr"])


def _fine_tune(batch: dict, loss_weights: dict[str, float], recipe) -> tuple[tuple[float, float], tuple[float, float]]:
    """STEPS GT-free steps of the shipped weights on `batch` with the recipe's optimiser, lr and warmup.

    Returns:
        ((AbsRel, conf/regr) before, (AbsRel, conf/regr) after).
    """
    torch.manual_seed(0)
    module = Endo3RLitModule(
        model_cfg=load_model_config("tiny").to_dict(),
        loss_cfg={"weights": loss_weights},
        optim_cfg={},
        init_ckpt=str(demo_weights_path()),
    )
    module.load_init()
    before = _quality(module, batch)
    start = {k: v.clone() for k, v in module.net.state_dict().items()}
    # The recipe's optimiser and schedule (AdamW groups, linear warmup), as the LightningModule builds them.
    o = recipe.optim
    lr = float(o.lr)
    opt = torch.optim.AdamW(param_groups(module.net, float(o.weight_decay)), lr=lr, betas=(0.9, 0.95))
    for step in range(STEPS):
        for g in opt.param_groups:
            g["lr"] = lr * lr_factor(step, int(o.warmup_steps), int(recipe.trainer.max_steps), lr, float(o.min_lr))
        _, loss, details = module._loss(batch)
        # Every active GT-free term must actually see pixels, or the test would pass vacuously.
        for term in ("flow", "depth"):
            assert not loss_weights[term] or details[f"{term}/n"] > 0, details
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.net.parameters(), 1.0)
        opt.step()
    moved = max(float((v - start[k]).abs().max()) for k, v in module.net.state_dict().items() if v.is_floating_point())
    assert moved > 1e-5  # the steps changed the weights
    return before, _quality(module, batch)


def _recipe():
    weights = demo_weights_path()
    if not weights.is_file():
        pytest.skip(f"{weights} missing (python -m endo3r.demo_train rebuilds it)")
    recipe = OmegaConf.load(REPO / "configs" / "train" / "selfsup_demo.yaml")
    assert recipe.loss.weights.conf == 0.0  # the recipe under test is GT-free
    return recipe


def test_gt_free_steps_keep_the_shipped_geometry(shards):
    recipe = _recipe()
    batch = first_clips(shards.cache, 2)
    assert bool(batch["sup"]["flow"].all()) and bool(batch["sup"]["depth"].all())
    (abs_rel0, regr0), (abs_rel1, regr1) = _fine_tune(batch, dict(recipe.loss.weights), recipe)
    print(f"AbsRel {abs_rel0:.4f} -> {abs_rel1:.4f}, conf/regr {regr0:.4f} -> {regr1:.4f}")
    # The clip's pointmaps as a whole (every frame, in frame-0 coordinates) must not get worse: L_Dflow is exact at GT
    # geometry (0.11 px on these clips against 2.2 px at the start), so it pulls towards it (measured: -12%).
    assert regr1 <= 1.05 * regr0, (regr0, regr1)
    # Frame-0 depth is only loosely held: L_Dflow does not constrain depth along frame 0's rays, and the SGBM
    # pseudo-depth at 80x64 is itself far from GT (AbsRel ~0.15 after the best affine fit in inverse depth), so it
    # drifts (measured +31% after these steps). A collapsing term takes it several-fold; 1.5x separates the two.
    assert abs_rel1 <= 1.5 * abs_rel0, (abs_rel0, abs_rel1)


def test_the_guard_catches_a_destructive_label(shards):
    """Negative control: the same steps with L_dep on noise instead of the pseudo-depth break the geometry guard."""
    recipe = _recipe()
    batch = dict(first_clips(shards.cache, 2))
    g = torch.Generator().manual_seed(0)
    batch["depth_pseudo"] = torch.rand(batch["depth_pseudo"].shape, generator=g) * 3 + 0.1
    (_, regr0), (_, regr1) = _fine_tune(batch, {"flow": 0.0, "depth": 1.0, "conf": 0.0}, recipe)
    print(f"noise label: conf/regr {regr0:.4f} -> {regr1:.4f}")
    assert regr1 > 1.05 * regr0, (regr0, regr1)  # measured +11%
