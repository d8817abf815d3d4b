"""The "fine-tune on my own videos" workflow end to end, through the shipped configs (videos dataset and mix,
exp=finetune_videos): two uncalibrated mono videos of the same file name in nested folders are prepared with the
default pseudo-depth backend (a toy Depth Anything V2 saved in its real format), then a tiny Endo3R is fine-tuned
for 2 steps from a random-weights checkpoint saved in the released `{'model': state_dict}` layout.
"""

from __future__ import annotations

import csv
import json
import math
import tarfile
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from endo3r.data._video import write_video
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.training.train import compose, run

REPO = Path(__file__).resolve().parents[2]
FRAMES, CLIP, STEP = 8, 4, 2


@dataclass
class Prepared:
    """A prepared `videos` mix in a temporary cache."""

    cache: Path
    """Cache root holding the pack shards."""
    overrides: list[str]
    """The prepare overrides (data.prepare_overrides of the training run)."""
    init_ckpt: Path
    """Random tiny weights in the released layout."""


@pytest.fixture(scope="module")
def prepared(tmp_path_factory, save_tiny_depth_anything) -> Prepared:
    from pipeline import RunOptions, prepare
    from pipeline import compose as compose_prepare

    base = tmp_path_factory.mktemp("finetune_videos")
    raw = base / "raw"
    for site, seed in (("site_a", 3), ("site_b", 4)):  # the same file name in two folders: two sequences
        clip = generate(SyntheticConfig(num_frames=FRAMES, width=96, height=80, texture_face_px=64, seed=seed))
        write_video(raw / site / "case1.mp4", clip.left, clip.fps)
    da = base / "tiny-depth-anything"
    save_tiny_depth_anything(da, image_size=28, head_gain=1e7)  # O(1) outputs keep its alignment fits conditioned
    overrides = [
        f"datasets.videos.source.root={raw}",
        "stages.rectify.params.width=80",
        "stages.rectify.params.height=64",
        f"stages.pack.params.clip_len={CLIP}",
        f"stages.pack.params.clip_step={STEP}",
        f"stages.video_depth.params.depth_anything_v2.model={da}",
        "stages.video_depth.params.depth_anything_v2.input_size=28",
    ]
    cache = base / "cache"
    result = prepare(compose_prepare(REPO / "configs", ["mix=videos", f"cache_root={cache}", *overrides]), RunOptions())
    assert result.ok, [(o.stage, o.state, o.failed) for o in result.outcomes]

    from endo3r.model.config import ModelConfig, load_model_config
    from endo3r.model.endo3r import Endo3R

    torch.manual_seed(123)  # not the run's seed 0: the fine-tuned weights must come from this file
    net = Endo3R(ModelConfig(**load_model_config("tiny").to_dict()))
    init = base / "weights" / "endo3r.pth"
    init.parent.mkdir()
    torch.save({"model": net.state_dict()}, init)
    return Prepared(cache=cache, overrides=overrides, init_ckpt=init)


def _metas(cache: Path) -> list[dict]:
    out = []
    for shard in sorted((cache / "videos" / "pack").glob("*/*/*.tar")):
        with tarfile.open(shard) as tar:
            out += [json.load(tar.extractfile(m)) for m in tar if m.name.endswith("meta.json")]
    return out


def test_packed_clips_are_self_supervised_per_video(prepared):
    metas = _metas(prepared.cache)
    assert sorted({m["sequence"] for m in metas}) == ["site_a_case1", "site_b_case1"]
    assert len(metas) == 2 * ((FRAMES - CLIP) // STEP + 1)
    for m in metas:
        assert m["dataset"] == "videos" and len(m["frames"]) == CLIP
        assert m["supervision"] == {"conf": False, "flow": True, "depth": True, "metric": False}


def _cfg(prepared: Prepared, run_dir: Path, *extra: str):
    cfg = compose(
        [
            "mix=videos",
            "exp=finetune_videos",
            "model=tiny",
            f"run_dir={run_dir}",
            f"cache_root={prepared.cache}",
            "trainer.max_steps=2",
            "trainer.accelerator=cpu",
            "trainer.devices=1",
            "trainer.log_every_n_steps=1",
            "trainer.val_check_interval=2",
            "trainer.enable_progress_bar=false",
            "optim.warmup_steps=1",
            "data.batch_size=1",
            "data.num_workers=0",
            "data.samples_per_epoch=4",
            "data.val_batches=1",
            *extra,
        ]
    )
    cfg.data.prepare_overrides = list(prepared.overrides)  # a list, not a dotlist: the paths stay verbatim
    return cfg


def test_recipe_is_gt_free_and_lower_lr():
    cfg, default = compose(["exp=finetune_videos"]), compose([])
    assert cfg.mix == "videos" and cfg.loss.weights["conf"] == 0.0
    assert cfg.loss.weights["flow"] > 0 and cfg.loss.weights["depth"] > 0
    assert cfg.optim.lr < default.optim.lr and cfg.init_ckpt


def test_fine_tune_two_steps_from_a_released_layout_checkpoint(prepared, tmp_path):
    run_dir = tmp_path / "run"
    trainer = run(_cfg(prepared, run_dir, f"init_ckpt={prepared.init_ckpt}"))
    assert trainer.global_step == 2
    last = run_dir / "checkpoints" / "last.ckpt"
    assert last.is_file()
    with open(next((run_dir / "logs").rglob("metrics.csv"))) as f:
        rows = list(csv.DictReader(f))
    losses = [float(r["train/loss"]) for r in rows if r.get("train/loss")]
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses)
    depth_n = [float(r["train/depth/n"]) for r in rows if r.get("train/depth/n")]
    assert depth_n and min(depth_n) > 0  # L_dep saw pseudo-depth pixels: the label path is live
    assert any(r.get("val/videos/loss") for r in rows)  # the last video was held out and scored
    # Fine-tuned from the file, not from the run's own seeded init: 2 steps at lr 5e-6 barely move the weights.
    start = torch.load(prepared.init_ckpt, weights_only=True)["model"]
    trained = torch.load(last, map_location="cpu", weights_only=False)["state_dict"]
    moved = [float((trained[f"net.{k}"] - v).abs().max()) for k, v in start.items() if v.is_floating_point()]
    assert max(moved) < 1e-3 and max(moved) > 0, max(moved)
    assert {g["initial_lr"] for g in trainer.optimizers[0].param_groups} == {5e-6}  # the recipe's lr reached AdamW


def test_missing_init_checkpoint_fails_naming_it(prepared, tmp_path, monkeypatch):
    monkeypatch.setenv("ENDO3R_WEIGHTS", str(tmp_path / "no_weights"))
    cfg = _cfg(prepared, tmp_path / "run")
    assert cfg.init_ckpt == str(tmp_path / "no_weights" / "endo3r.pth")  # the recipe's default place
    with pytest.raises(FileNotFoundError, match=r"no_weights/endo3r\.pth not found"):
        run(cfg)
