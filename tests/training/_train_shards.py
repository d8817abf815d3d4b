"""Tiny synthetic pack shards of two datasets for the training tests (the session fixture is in conftest.py).

A copy of the real configs in a temporary folder gets the raw root and the tiny sizes baked into the dataset
yamls, plus a second dataset `synthetic_b` (the same raw clips under another name) and a mix `two` that weights
them 0.75 / 0.25; `mix=synthetic` keeps the real single-dataset mix.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
W, H, FRAMES, CLIP = 80, 64, 10, 4
STAGE_OVERRIDES = [
    f"stages.rectify.params.width={W}",
    f"stages.rectify.params.height={H}",
    f"stages.pack.params.clip_len={CLIP}",
    "stages.pack.params.clip_step=3",
    "stages.stereo_depth.params.sgbm.num_disparities=16",
]
MIX_WEIGHTS = {"synthetic": 0.75, "synthetic_b": 0.25}


@dataclass
class Shards:
    """Where the session's shards and configs are."""

    configs: Path
    """The temporary configs folder."""
    cache: Path
    """The cache root holding both datasets' pack outputs."""
    overrides: list[str]
    """Prepare overrides the shards were made with (data.prepare_overrides)."""


def _dataset_yaml(name: str, raw: Path) -> dict:
    data = yaml.safe_load((REPO / "configs" / "datasets" / "synthetic.yaml").read_text())
    data["name"] = name
    data["source"]["root"] = str(raw)
    data["source"]["generate"] = {"sequences": 2, "frames": FRAMES, "width": W, "height": H}
    return data


def make_shards(base: Path) -> Shards:
    """Prepare both datasets' shards under `base` (about 15 s on 2 cores)."""
    from pipeline import RunOptions, compose, prepare

    configs = base / "configs"
    shutil.copytree(REPO / "configs", configs)
    raw = base / "raw" / "synthetic"
    for name in MIX_WEIGHTS:
        (configs / "datasets" / f"{name}.yaml").write_text(yaml.safe_dump(_dataset_yaml(name, raw)))
    mix = {"datasets": [{"name": n, "weight": w} for n, w in MIX_WEIGHTS.items()]}
    (configs / "mixes" / "two.yaml").write_text(yaml.safe_dump(mix))
    cache = base / "cache"
    result = prepare(compose(configs, ["mix=two", f"cache_root={cache}", *STAGE_OVERRIDES]), RunOptions())
    assert result.ok, [(o.stage, o.state, o.failed) for o in result.outcomes]
    return Shards(configs=configs, cache=cache, overrides=list(STAGE_OVERRIDES))


def first_clips(cache: Path, n: int = 2) -> dict:
    """The first `n` clips of the synthetic pack shards under `cache`, collated (the same clips on every call)."""
    import webdataset as wds

    from endo3r.training.data import collate, sample_to_contract

    urls = sorted(str(p) for p in (cache / "synthetic" / "pack").glob("*/*/*.tar"))
    assert urls, f"no pack shards under {cache}"
    items = []
    for sample in wds.WebDataset(urls, shardshuffle=False, empty_check=False).decode():
        items.append(sample_to_contract(sample))
        if len(items) == n:
            break
    return collate(items)


def tiny_overrides(shards, run_dir, *extra: str) -> list[str]:
    """The real default.yaml, shrunk: tiny model, CPU, the session's shards, no progress bar."""
    return [
        "mix=synthetic",
        "exp=tiny",
        "model=tiny",
        f"run_dir={run_dir}",
        f"cache_root={shards.cache}",
        f"configs_dir={shards.configs}",
        "trainer.accelerator=cpu",
        "trainer.devices=1",
        "trainer.log_every_n_steps=1",
        "trainer.val_check_interval=2",
        "trainer.checkpoint_every_n_steps=1",
        "trainer.enable_progress_bar=false",
        "optim.warmup_steps=1",
        "optim.lr=1e-3",
        "data.batch_size=1",
        "data.num_workers=0",
        "data.samples_per_epoch=4",
        "data.val_batches=1",
        f"data.prepare_overrides=[{','.join(shards.overrides)}]",
        *extra,
    ]
