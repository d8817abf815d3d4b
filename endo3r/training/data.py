"""`Endo3RDataModule`: webdataset pipelines over the `pack` shards of a dataset mix, collated into the batch contract.

The shards are found by recomputing each dataset's `pack` cache key from the current configs (the same
composition `make prepare-data` uses), so training never reads shards made with other parameters. Training draws
from one resampled pipeline per dataset, mixed by the mix weights (`wds.RandomMix`); validation runs one
non-resampled loader per dataset over held-out sequences (the last `val_units` units of each dataset).

Batch contract (B clips of T frames):

    rgb (B,T,3,H,W) float32 in [-1,1]; K (B,3,3); T_wc (B,T,4,4); depth (B,T,H,W) mm + depth_valid (bool);
    flow_fwd (B,T-1,2,H,W) px + flow_valid (B,T-1,H,W); depth_pseudo (B,T,H,W) + depth_pseudo_valid;
    sup {conf, flow, depth, metric}: (B,) bool; meta: list of B dicts.

A label a sample lacks is zeros, its validity False and its supervision flag False.
"""

from __future__ import annotations

import hashlib
import json
import logging
import random
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset

log = logging.getLogger(__name__)

SUP_FLAGS = ("conf", "flow", "depth", "metric")
"""Supervision flags of `meta.json` and `batch["sup"]`."""


@dataclass
class DataConfig:
    """`data:` section of the training config."""

    batch_size: int = 2
    """Clips per batch (per device)."""
    num_workers: int = 2
    """DataLoader worker processes (0 = in the main process)."""
    samples_per_epoch: int = 10000
    """Clips per epoch across all workers of one device; the epoch is samples_per_epoch // batch_size batches."""
    shuffle_buffer: int = 64
    """Sample shuffle buffer of each dataset's pipeline (0 = none)."""
    seed: int = 0
    """Base seed of the mixing and shuffling; workers derive theirs from (seed, rank, worker, epoch)."""
    val_units: int = 1
    """Sequences per dataset held out for validation (the last ones by name); 0 = no validation."""
    val_batches: int = 4
    """Validation batches per dataset (0 = all of the held-out sequences)."""
    prepare_overrides: list[str] = field(default_factory=list)
    """Extra `key=value` overrides for the prepare composition (must match the ones `make prepare-data` used)."""


@dataclass
class PackSource:
    """The pack output of one dataset of the mix."""

    name: str
    """Dataset id."""
    weight: float
    """Mixing weight (normalised over the mix)."""
    train_urls: list[str]
    """Shard paths used for training."""
    val_urls: list[str]
    """Shard paths of the held-out sequences."""
    train_samples: int
    """Clips in the training shards."""
    val_samples: int
    """Clips in the validation shards."""


def prepare_hint(mix: str, overrides: list[str]) -> str:
    """The command that makes the shards this training run needs."""
    args = f" ARGS={shlex.quote(' '.join(overrides))}" if overrides else ""
    return f"make prepare-data MIX={mix}{args}"


def find_pack_sources(
    configs_dir: Path | str, mix: str, cache_root: str, overrides: list[str], val_units: int
) -> list[PackSource]:
    """Locate every mix dataset's finished `pack` output by recomputing its cache key from the current configs.

    Args:
        configs_dir: the configs folder (holding prepare.yaml and mixes/).
        mix: mix name (configs/mixes/<mix>.yaml).
        cache_root: the cache folder `make prepare-data` wrote to.
        overrides: extra prepare overrides (`stages.pack.params.clip_len=4`, ...).
        val_units: sequences per dataset held out for validation.

    Raises:
        FileNotFoundError: a dataset's pack output (for the current key) is missing, with the prepare command.
        ValueError: config problems; a dataset with too few sequences to hold `val_units` out.
    """
    import pipeline
    from pipeline.keys import HASH_CACHE_NAME, FileHashCache
    from pipeline.plan import load_final, plan_dataset
    from pipeline.store import MANIFEST_NAME

    prep_overrides = [f"mix={mix}", f"cache_root={cache_root}", *overrides]
    cfg = pipeline.compose(Path(configs_dir), prep_overrides)
    hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=True)
    hint = prepare_hint(mix, [f"cache_root={cache_root}", *overrides])
    sources = []
    for name, ds in cfg.datasets.items():
        if ds.weight <= 0:
            log.info("dataset %s has weight %s in mix %s: skipped", name, ds.weight, mix)
            continue
        plan = plan_dataset(cfg, ds, hashes)
        if "pack" not in plan.stages:
            raise ValueError(f"configs/datasets/{name}.yaml: its stages {ds.stages} do not include 'pack'")
        pack = plan.stages["pack"]
        final, manifest_path = pack.dirs.final, pack.dirs.final / MANIFEST_NAME
        records = load_final(pack)
        if records is None:
            raise FileNotFoundError(
                f"dataset {name!r}: no finished pack output for the current configs at {final} "
                f"(key {pack.key[:16]}); make it with: {hint}"
            )
        unit_ids = sorted(records)
        if not unit_ids:
            raise ValueError(f"{manifest_path}: lists no units")
        if val_units and val_units >= len(unit_ids):
            raise ValueError(
                f"config key data.val_units={val_units}: dataset {name!r} has only {len(unit_ids)} sequence(s); "
                "at least one must remain for training (set data.val_units=0 to disable validation)"
            )
        split = len(unit_ids) - val_units
        train_urls, val_urls, counts = [], [], [0, 0]
        for i, uid in enumerate(unit_ids):
            shards = records[uid].info.get("shards")
            if not isinstance(shards, list):
                raise ValueError(f"{manifest_path}: units[{uid!r}].info.shards is missing (expected a list)")
            for s in shards:
                path = final / uid / s["shard"]
                if not path.is_file():
                    raise FileNotFoundError(f"{manifest_path}: lists shard {path}, which does not exist; rerun: {hint}")
                (train_urls if i < split else val_urls).append(str(path))
                counts[0 if i < split else 1] += int(s["samples"])
        if counts[0] == 0:
            raise ValueError(f"{manifest_path}: the training sequences of {name!r} hold no clips")
        sources.append(PackSource(name, ds.weight, train_urls, val_urls, counts[0], counts[1]))
    if not sources:
        raise ValueError(f"configs/mixes/{mix}.yaml: no dataset has a positive weight")
    return sources


# ---- sample conversion and collation ------------------------------------------------------------------------


def _array(sample: dict, field_name: str, dtype, shape: tuple[int, ...], where: str) -> np.ndarray | None:
    if field_name not in sample:
        return None
    a = np.asarray(sample[field_name])
    if a.shape != shape:
        raise ValueError(f"{where}: field {field_name} has shape {a.shape}, expected {shape}")
    return a.astype(dtype, copy=False)


def sample_to_contract(sample: dict) -> dict[str, Any]:
    """One decoded webdataset sample (fields `rgb.npy`, `meta.json`, ...) -> one item of the batch contract.

    Raises:
        ValueError: a field with the wrong shape or a missing `rgb.npy` / `meta.json`, naming the sample key.
    """
    where = f"sample {sample.get('__key__')!r} ({sample.get('__url__')})"
    if "rgb.npy" not in sample or "meta.json" not in sample:
        raise ValueError(f"{where}: needs rgb.npy and meta.json, has {sorted(k for k in sample if '.' in k)}")
    rgb = np.asarray(sample["rgb.npy"])
    if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.shape[0] < 2:
        raise ValueError(f"{where}: rgb.npy must be (T>=2,H,W,3) uint8, got {rgb.dtype} {rgb.shape}")
    meta = sample["meta.json"]
    if isinstance(meta, bytes | str):
        meta = json.loads(meta)
    T, H, W = rgb.shape[:3]
    flags = dict(meta.get("supervision") or {})

    K = _array(sample, "k.npy", np.float32, (3, 3), where)
    T_wc = _array(sample, "t_wc.npy", np.float32, (T, 4, 4), where)
    depth = _array(sample, "depth.npy", np.float32, (T, H, W), where)
    flow = _array(sample, "flow_fwd.npy", np.float32, (T - 1, H, W, 2), where)
    flow_valid = _array(sample, "flow_valid.npy", bool, (T - 1, H, W), where)
    pseudo = _array(sample, "depth_pseudo.npy", np.float32, (T, H, W), where)
    pseudo_valid = _array(sample, "depth_pseudo_valid.npy", bool, (T, H, W), where)

    # Labels stored as float16 may hold inf/NaN: such pixels are invalid and their values zeroed, so that a masked-out
    # pixel can never leak a NaN into a loss through 0 * NaN. Finite values stay as stored, valid or not.
    if depth is not None:
        finite = np.isfinite(depth)
        depth_valid = finite & (depth > 0)
        depth = np.where(finite, depth, 0.0).astype(np.float32)
    else:
        depth, depth_valid = np.zeros((T, H, W), np.float32), np.zeros((T, H, W), bool)
    if flow is not None:
        finite = np.isfinite(flow).all(-1)
        flow_valid = finite & (flow_valid if flow_valid is not None else True)
        flow = np.where(finite[..., None], flow, 0.0).astype(np.float32)
    else:
        flow, flow_valid = np.zeros((T - 1, H, W, 2), np.float32), np.zeros((T - 1, H, W), bool)
    if pseudo is not None:
        finite = np.isfinite(pseudo)
        pseudo_valid = finite & (pseudo_valid if pseudo_valid is not None else True)
        pseudo = np.where(finite, pseudo, 0.0).astype(np.float32)
    else:
        pseudo, pseudo_valid = np.zeros((T, H, W), np.float32), np.zeros((T, H, W), bool)
    has_pose = T_wc is not None
    sup = {
        "conf": bool(flags.get("conf", False)) and has_pose and bool(depth_valid.any()),
        "flow": bool(flags.get("flow", False)) and bool(flow_valid.any()),
        "depth": bool(flags.get("depth", False)) and bool(pseudo_valid.any()),
        "metric": bool(flags.get("metric", False)),
    }
    return {
        "rgb": torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float() / 127.5 - 1.0,
        "K": torch.from_numpy(K if K is not None else np.zeros((3, 3), np.float32)),
        "T_wc": torch.from_numpy(T_wc if has_pose else np.zeros((T, 4, 4), np.float32)),
        "depth": torch.from_numpy(depth),
        "depth_valid": torch.from_numpy(depth_valid),
        "flow_fwd": torch.from_numpy(np.ascontiguousarray(flow.transpose(0, 3, 1, 2))),
        "flow_valid": torch.from_numpy(np.ascontiguousarray(flow_valid)),
        "depth_pseudo": torch.from_numpy(pseudo),
        "depth_pseudo_valid": torch.from_numpy(np.ascontiguousarray(pseudo_valid)),
        "sup": sup,
        "meta": meta,
    }


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack contract items into a batch (see the module docstring).

    Raises:
        ValueError: items of different shapes (e.g. clip lengths or resolutions differ across the mix's datasets).
    """
    if not items:
        raise ValueError("collate: empty list of samples")
    batch: dict[str, Any] = {}
    for key in items[0]:
        if key.startswith("__"):  # webdataset's map re-adds __key__ / __url__; the meta names the clip instead
            continue
        if key == "meta":
            batch[key] = [it["meta"] for it in items]
        elif key == "sup":
            batch[key] = {f: torch.tensor([bool(it["sup"][f]) for it in items]) for f in SUP_FLAGS}
        else:
            shapes = {tuple(it[key].shape) for it in items}
            if len(shapes) > 1:
                where = [(it["meta"].get("dataset"), it["meta"].get("sequence")) for it in items]
                raise ValueError(f"collate: field {key!r} has different shapes {sorted(shapes)} across {where}")
            batch[key] = torch.stack([it[key] for it in items])
    return batch


# ---- pipelines ----------------------------------------------------------------------------------------------


def _make_seed(*parts: int) -> int:
    return int.from_bytes(hashlib.sha256(repr(parts).encode()).digest()[:8], "little")


class SeededMix(IterableDataset):
    """`wds.RandomMix` over per-dataset pipelines, seeded from (seed, rank, worker, epoch) at every iteration.

    RandomMix draws from the global `random`, and every worker would otherwise start from the same state;
    `set_epoch` (called by `EpochSeed` before each training epoch) changes the draws between epochs.
    """

    def __init__(self, datasets: list, probs: list[float], seed: int):
        super().__init__()
        self.datasets = datasets
        self.probs = probs
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Epoch entering the seed of the next iteration."""
        self.epoch = int(epoch)

    def __iter__(self):
        import webdataset as wds

        rank, _, worker, _ = wds.utils.pytorch_worker_info()
        s = _make_seed(self.seed, rank, worker, self.epoch)
        random.seed(s)
        np.random.seed(s % 2**32)
        return iter(wds.RandomMix(self.datasets, probs=self.probs))


def _dataset_pipeline(urls: list[str], resampled: bool, shuffle: int, seed: int):
    import webdataset as wds

    # shardshuffle: a resampled shard list already draws shards at random (webdataset 1.0.2 ignores and warns on
    # any other value there); the validation lists are read in order.
    ds = wds.WebDataset(
        urls,
        resampled=resampled,
        shardshuffle=False,
        nodesplitter=wds.split_by_node,
        workersplitter=wds.split_by_worker,
        empty_check=resampled,  # a validation rank or worker may get no shard at all
        seed=seed,
    )
    if shuffle > 0:
        ds = ds.shuffle(shuffle)
    return ds.decode().map(sample_to_contract)


def train_pipeline(sources: list[PackSource], cfg: DataConfig, world_size: int = 1) -> SeededMix | Any:
    """The training IterableDataset: mixed, batched (collated) and bounded to one epoch per worker.

    Args:
        sources: from `find_pack_sources`.
        cfg: the data config.
        world_size: devices (epochs are counted per device).
    """
    import webdataset as wds

    weights = [s.weight for s in sources]
    total = float(sum(weights))
    mix = SeededMix(
        [_dataset_pipeline(s.train_urls, True, cfg.shuffle_buffer, cfg.seed + i) for i, s in enumerate(sources)],
        [w / total for w in weights],
        cfg.seed,
    )
    n_batches = max(1, cfg.samples_per_epoch // cfg.batch_size)
    per_worker = -(-n_batches // max(1, cfg.num_workers))
    pipe = wds.DataPipeline(mix, wds.batched(cfg.batch_size, collation_fn=collate, partial=False))
    # with_epoch after batching counts batches; every rank yields the same number (no DDP stalls).
    return pipe.with_epoch(per_worker), mix


def val_pipeline(source: PackSource, cfg: DataConfig):
    """One dataset's validation IterableDataset: its held-out shards in order, batched, at most `val_batches`."""

    ds = _dataset_pipeline(source.val_urls, False, 0, cfg.seed)
    ds = ds.batched(cfg.batch_size, collation_fn=collate, partial=True)
    if cfg.val_batches > 0:
        ds = ds.slice(cfg.val_batches)
    return ds


def _seed_worker(worker_id: int) -> None:
    # torch seeds each worker's torch RNG; numpy and random follow it so augmentations differ across workers.
    s = torch.initial_seed() % 2**32
    np.random.seed(s)
    random.seed(s)


class Endo3RDataModule(L.LightningDataModule):
    """Training and validation loaders over the `pack` shards of a mix.

    Args:
        mix: mix name (configs/mixes/<mix>.yaml).
        cache_root: cache folder of `make prepare-data`.
        data: the `data:` config (DataConfig or a plain dict of its fields).
        configs_dir: the configs folder.
    """

    def __init__(self, mix: str, cache_root: str, data: DataConfig | dict, configs_dir: Path | str = "configs"):
        super().__init__()
        self.mix = mix
        self.cache_root = str(cache_root)
        self.cfg = data if isinstance(data, DataConfig) else DataConfig(**data)
        if self.cfg.batch_size < 1 or self.cfg.num_workers < 0 or self.cfg.samples_per_epoch < self.cfg.batch_size:
            raise ValueError(
                "config keys data.batch_size >= 1, data.num_workers >= 0 and data.samples_per_epoch >= batch_size "
                f"are required (got {self.cfg.batch_size}, {self.cfg.num_workers}, {self.cfg.samples_per_epoch})"
            )
        self.configs_dir = Path(configs_dir)
        self.sources: list[PackSource] | None = None
        self._mix: SeededMix | None = None

    def setup(self, stage: str | None = None) -> None:
        """Find the shards (fails fast with the prepare command when a dataset's pack output is missing)."""
        if self.sources is None:
            self.sources = find_pack_sources(
                self.configs_dir, self.mix, self.cache_root, list(self.cfg.prepare_overrides), self.cfg.val_units
            )
            for s in self.sources:
                log.info(
                    "%s: weight %.3f, %d training clips in %d shards, %d validation clips",
                    s.name,
                    s.weight,
                    s.train_samples,
                    len(s.train_urls),
                    s.val_samples,
                )

    @property
    def val_names(self) -> list[str]:
        """Dataset ids of the validation loaders, in dataloader_idx order."""
        self.setup()
        return [s.name for s in self.sources if s.val_urls]

    def set_epoch(self, epoch: int) -> None:
        """Reseed the training mix for `epoch` (the workers copy it when the epoch's iterator starts)."""
        if self._mix is not None:
            self._mix.set_epoch(epoch)

    def _loader(self, dataset) -> DataLoader:
        return DataLoader(
            dataset,
            batch_size=None,  # the pipeline batches inside each worker
            num_workers=self.cfg.num_workers,
            worker_init_fn=_seed_worker,
            persistent_workers=False,  # so each epoch's workers see the new epoch seed
            pin_memory=torch.cuda.is_available(),
        )

    def train_dataloader(self) -> DataLoader:
        """The mixed, resampled training loader."""
        self.setup()
        world = self.trainer.world_size if self.trainer is not None else 1
        dataset, self._mix = train_pipeline(self.sources, self.cfg, world)
        return self._loader(dataset)

    def val_dataloader(self) -> list[DataLoader]:
        """One loader per dataset with held-out sequences (empty list when validation is off)."""
        self.setup()
        return [self._loader(val_pipeline(s, self.cfg)) for s in self.sources if s.val_urls]
