"""`Endo3RDataModule`: webdataset pipelines over the `pack` shards of a dataset mix, collated into the batch contract.

The shards are found by recomputing each dataset's `pack` cache key from the current configs (the same
composition `make prepare-data` uses), so training never reads shards made with other parameters. Training draws
from one resampled stream per dataset, mixed by the mix weights (`SeededMix`); validation runs one
non-resampled loader per dataset over held-out sequences (the last `val_sequences` sequences of each dataset; units
cut from one video, Endomapper's segments, count as one and are held out together).

Batch contract (B clips of T frames):

    rgb (B,T,3,H,W) float32 in [-1,1]; K (B,3,3); T_wc (B,T,4,4); depth (B,T,H,W) mm + depth_valid (bool);
    flow_fwd (B,T-1,2,H,W) px + flow_valid (B,T-1,H,W); depth_pseudo (B,T,H,W) + depth_pseudo_valid;
    sup {conf, flow, depth, metric}: (B,) bool; meta: list of B dicts.

A label a sample lacks is zeros, its validity False and its supervision flag False.

Several GPUs and nodes (DDP). Lightning launches and connects the processes; this module only gives each one its
own data. One machine with N GPUs:

    python -m endo3r.training.train mix=<mix> exp=<exp> trainer.devices=N trainer.strategy=ddp

(Every trainable parameter is in the loss graph: the two checkpoint-layout leftovers that never run, the
MAE mask token and the deepest DPT fusion block's skip unit, are frozen, so plain `ddp` needs no unused-parameter
search.)
Several machines: the same command with `trainer.num_nodes=M` on every node, plus MASTER_ADDR, MASTER_PORT and
NODE_RANK in each node's environment (torchrun sets them too); under SLURM, `srun` one task per GPU with
`--ntasks-per-node=N` and Lightning reads the ranks from the SLURM environment by itself. On the CPU, two gloo
processes: `trainer.accelerator=cpu trainer.devices=2` and the same strategy. `data.batch_size` and
`data.samples_per_epoch` are per process, so the global batch is N * M * batch_size (* accumulate_grad_batches).

What is guaranteed about the data split:

- Training: the shards are resampled, so they are not partitioned across ranks. Each rank and each DataLoader
  worker draws its own endless stream (dataset by the mix weights, shard with replacement, shuffle buffer) from
  generators seeded with (data.seed, global rank, worker, epoch, the global step the epoch started at): streams
  of different ranks or workers are independent and never copies of each other, the same rank and worker with
  the same seed reproduce theirs (for a fixed num_workers), and a resumed run draws new clips rather than
  replaying its epoch's beginning. Every rank yields exactly `samples_per_epoch // batch_size` batches per
  epoch, shared out over its workers, so no rank waits for another at an epoch's end. An epoch resumed part-way
  yields only the batches it had left, so it ends at the step an uninterrupted run's would and every later epoch
  starts at the same step with the same seed: from the next epoch on, a resumed run trains on the clips of an
  uninterrupted one. A checkpoint saved on an epoch's last batch resumes with the next epoch's stream.
- Validation: not split by node. Every rank reads the same held-out batches in the same order (at most
  `val_batches` per dataset, planned per shard from the pack manifest, so the same batches whatever
  `data.num_workers`; the shards are dealt out over the DataLoader workers), so every rank runs the same
  number of validation steps (nothing can deadlock on a rank without data) and the metrics rank 0 logs cover the
  whole held-out set, as on one device; the other ranks' validation work is redundant.
- `data.log_samples=true` appends every consumed batch's clip ids (`clip_id`) per rank to
  `<run_dir>/samples/rank<r>.jsonl`, to check what each rank trained and validated on.

Clip reversal (`data.reverse_prob`, training only; Spann3R's sampling, which the released Endo3R code keeps,
reverses a clip with p = 0.5). Each drawn training clip is reversed with that probability, decided by its own
seeded stream (seeded like the others, so a re-run or resumed stream reverses the same clips, and switching reversal
on or off never changes which clips are drawn). A reversed clip is the clip `pack` would have written for the same
frames in reverse order (`reverse_sample`): per-frame arrays reversed along T; `pack`'s `flow_bwd[t]` maps clip
frame t+1 back to frame t on frame t+1's grid (stages/optical_flow.py), so the new forward flow is
`flow_fwd'[t] = flow_bwd[T-2-t]` and the new backward flow `flow_bwd'[t] = flow_fwd[T-2-t]`, with their validities
swapped alike; `T_wc` is reversed and keeps its world (the contract's world is the sequence's frame 0, not the
clip's; the losses re-base on the clip's frame 0 themselves); `meta.frames` is reversed and `meta.reversed` is true.
Validation clips are never reversed.

Bad shards (`data.max_bad_shards`, `BadShardBudget`). `pack` writes shards atomically, so a bad one comes from a disk
fault or a partial copy of the cache: a shard whose size differs from the pack manifest's (checked before it is
opened), a tar that breaks off, a member that does not decode, or a sample `sample_to_contract` rejects. With the
default budget 0 the first one stops the run with a `DataError` naming the shard and the fault. With N > 0 each pipeline
(per DataLoader worker, see the field) skips them with one WARNING per distinct shard and raises once more than N
distinct shards were bad, listing them all. What is skipped: a shard of the wrong size entirely; of a tar that breaks
off mid-way, the samples from the fault on (and the one before it, which may be cut short); a sample that fails to
decode or convert, alone. Determinism: a bad shard still takes its draw from the shard stream, and the shuffle
buffer draws from its own stream, so the good shards are drawn exactly as with an intact cache; only the order in
which their clips leave the shuffle buffer shifts, from the first skipped clip on. Without any bad shard the streams
are the same whatever the budget.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import os
import random
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset

from endo3r import paths
from endo3r.data.schema import DataError

log = logging.getLogger(__name__)

SUP_FLAGS = ("conf", "flow", "depth", "metric")
"""Supervision flags of `meta.json` and `batch["sup"]`."""

REVERSE_PER_FRAME = ("rgb.npy", "t_wc.npy", "depth.npy", "depth_pseudo.npy", "depth_pseudo_valid.npy")
"""`pack` fields with one entry per clip frame (T, ...): reversed along T by `reverse_sample`."""
REVERSE_PAIRS = (("flow_fwd.npy", "flow_bwd.npy"), ("flow_valid.npy", "flow_valid_bwd.npy"))
"""`pack` fields with one entry per consecutive frame pair (T-1, ...): each swaps with its partner, reversed."""
REVERSE_UNCHANGED = ("k.npy",)
"""`pack` fields that do not depend on the frame order."""
REVERSE_STREAM = "clip reversal"
"""Name of the random stream that decides the clip reversals (a space: no dataset id can take it)."""
SHUFFLE_STREAM = "{} shuffle buffer"
"""Name of a dataset's shuffle-buffer stream (its shard draws use the dataset id; a space: no id can take it)."""
BAD_SHARDS_KEY = "data.max_bad_shards"
"""The config key of the bad-shard budget, named in every bad-shard error."""


def _check_count(key: str, value: Any, least: int, least_is: str | None = None) -> None:
    """ValueError naming `data.<key>` unless `value` is an integer >= `least` (`least_is`: how to name that bound)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
        bound = least_is if least_is else str(least)
        raise ValueError(f"config key data.{key} must be an integer >= {bound}, got {value!r}")


def check_max_bad_shards(value: int) -> int:
    """`data.max_bad_shards` as an int, or ValueError naming the key when it is not a count >= 0."""
    _check_count("max_bad_shards", value, 0, "0 (0 = stop at the first)")
    return int(value)


class MissingReversalRule(ValueError):
    """A pack field `reverse_sample` has no rule for (REVERSE_*): the code's gap, so never skipped as a bad shard."""


def check_reverse_prob(value: float) -> float:
    """`data.reverse_prob` as a float, or ValueError naming the key when it is not a probability."""
    try:
        p = float(value)
    except (TypeError, ValueError):
        p = float("nan")
    if isinstance(value, bool) or not 0.0 <= p <= 1.0:  # NaN fails both comparisons
        raise ValueError(f"config key data.reverse_prob must be a probability in [0, 1] (0 = off), got {value!r}")
    return p


@dataclass
class DataConfig:
    """`data:` section of the training config."""

    batch_size: int = 2
    """Clips per batch (per device)."""
    num_workers: int = 4
    """DataLoader worker processes (0 = in the main process)."""
    samples_per_epoch: int = 10000
    """Clips per epoch of each DDP rank (all its workers); an epoch is samples_per_epoch // batch_size batches."""
    shuffle_buffer: int = 64
    """Sample shuffle buffer of each dataset's pipeline (0 = none)."""
    seed: int = 0
    """Base seed of the mixing and shuffling; each rank and worker derives its own (see the module docstring)."""
    val_sequences: int = 1
    """Sequences per dataset held out for validation (the last by name; a video's segments count once); 0 = none."""
    val_batches: int = 4
    """Validation batches per dataset (0 = all of the held-out sequences)."""
    log_samples: bool = False
    """Append the clip ids of every consumed batch to `<run_dir>/samples/rank<r>.jsonl` (checks the DDP split)."""
    prepare_overrides: list[str] = field(default_factory=list)
    """Extra `key=value` overrides for the prepare composition (must match the ones `make prepare-data` used)."""
    reverse_prob: float = 0.5
    """Probability that a training clip is played backwards (0 = off; never validation clips)."""
    max_bad_shards: int = 0
    """Distinct bad shards (truncated, undecodable, wrong shapes) to skip with a warning before stopping; 0 = stop at
    the first. Counted per pipeline in each DataLoader worker (the training mix, each validation dataset) and per
    epoch (workers are started again each epoch), since workers are separate processes that share no counter: with W
    workers up to W * N may be skipped; with `num_workers=0` the main process's pipelines count over the whole run."""

    def __post_init__(self) -> None:
        self.reverse_prob = check_reverse_prob(self.reverse_prob)
        self.max_bad_shards = check_max_bad_shards(self.max_bad_shards)
        # one message per key: a negative count would silently mean "none" (shuffle_buffer, val_*)
        for key in ("num_workers", "shuffle_buffer", "val_sequences", "val_batches"):
            _check_count(key, getattr(self, key), 0)
        _check_count("batch_size", self.batch_size, 1)
        batch = self.batch_size
        _check_count("samples_per_epoch", self.samples_per_epoch, batch, f"data.batch_size ({batch})")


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
    shard_samples: dict[str, int]
    """Clips the pack manifest records for each shard path, every training and validation shard (plans the
    validation cap over the workers); checked once, when the source is made."""
    shard_bytes: dict[str, int] = field(default_factory=dict)
    """Size in bytes the pack manifest records for each shard path (a shard of another size is bad)."""
    size_hw: tuple[int, int] | None = None
    """(H, W) of its clips' frames: the rectify stage's output size (None when not known)."""
    supervision: PackSupervision | None = None
    """What its training clips can supervise, from the pack manifest (None when not known: `check_trainable`
    then has nothing to say about it)."""

    def __post_init__(self) -> None:
        counts = dict(self.shard_samples)
        for url in (*self.train_urls, *self.val_urls):
            n = _clip_count(counts.get(url))
            if n is None:
                raise ValueError(
                    f"dataset {self.name!r}: shard {url} has no clip count (shard_samples holds "
                    f"{counts.get(url)!r}; expected the integer >= 0 its pack manifest records)"
                )
            counts[url] = n
        self.shard_samples = counts

    def samples_of(self, url: str) -> int:
        """Clips in shard `url` (one of `train_urls` / `val_urls`: their counts were checked when it was made)."""
        return self.shard_samples[url]

    @property
    def train_samples(self) -> int:
        """Clips in the training shards."""
        return sum(self.shard_samples[url] for url in self.train_urls)

    @property
    def val_samples(self) -> int:
        """Clips in the validation shards."""
        return sum(self.shard_samples[url] for url in self.val_urls)


@dataclass
class PackSupervision:
    """The supervision a dataset's training clips carry, read from its pack manifest and plan (no shard opened)."""

    flags: dict[str, bool]
    """Each of `SUP_FLAGS`: true when the clips of at least one training unit have it (the units' `supervision`
    records)."""
    allowed: dict[str, bool]
    """The pack's `stages.pack.params.supervision`: the flags its config lets it set at all."""
    depth_sources: tuple[str, ...]
    """The training units' `depth_source` records ("gt", "stereo", "none"), distinct and sorted."""
    video_depth: str | None
    """The `stages.video_depth.params.backend` its pseudo-depth came from (None: no video_depth stage)."""
    stereo: bool
    """Its stages include stereo_depth (so `video_depth` may use the "stereo" backend)."""
    manifest: str
    """The pack manifest the flags come from."""

    def missing(self, term: str) -> str:
        """Why its clips lack `term`'s supervision (a loss term, one of `SUP_FLAGS`) and what would give it."""
        key = f"stages.pack.params.supervision.{term}"
        if not self.allowed.get(term, False):
            # the yaml may have switched a term off because the labels do not exist: say what they would be
            needs = " if it has GT or stereo depth and GT camera poses" if term == "conf" else ""
            return f"{term}: its pack was made with {key}=false; prepare it again with {key}=true{needs}"
        if term == "depth" and self.video_depth in (None, "none"):
            others = "video_depth_anything, or stereo" if self.stereo else "or video_depth_anything"
            return (
                f"depth: it has no pseudo-depth (stages.video_depth.params.backend={self.video_depth}); prepare it "
                f"with stages.video_depth.params.backend=depth_anything_v2 ({others})"
            )
        if term == "conf" and set(self.depth_sources) <= {"none"}:
            return "conf: it has no GT or stereo depth (a stereo dataset gets it from stereo_depth in its stages)"
        if term == "conf":
            return "conf: it has no GT camera poses (T_wc), which L_conf needs"
        return f"{term}: none of its training clips has the label"


def _unit_supervision(info: dict, uid: str, manifest_path: Path, hint: str) -> dict[str, bool]:
    """A pack unit record's `supervision` flags, checked (pack writes every one of `SUP_FLAGS` as a bool)."""
    flags = info.get("supervision")
    if not isinstance(flags, dict) or any(not isinstance(flags.get(f), bool) for f in SUP_FLAGS):
        raise ValueError(
            f"{manifest_path}: units[{uid!r}].info.supervision is {flags!r}, expected a mapping of each of "
            f"{', '.join(SUP_FLAGS)} to true or false (the pack stage writes it); rerun: {hint}"
        )
    return {f: flags[f] for f in SUP_FLAGS}


def _clip_count(value: Any) -> int | None:
    """`value` as a shard's clip count (an integer >= 0; a bool is none), or None when it is none."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        return None
    return int(value)


def prepare_hint(mix: str, overrides: list[str], configs_dir: Path | str | None = None) -> str:
    """The command that makes the shards this training run needs, reading the configs folder the run reads."""
    from endo3r.cli import prepare_line

    return prepare_line(mix, overrides, configs_dir=configs_dir)


_HELD_RUNS: dict[Path, int | None] = {}
"""Run lock of each pack key this process reads (held shared until it exits): `_hold_while_training`."""


def _hold_while_training(pack) -> None:
    """Hold the run lock of a pack key's folders, as a prepare working on it does, until this process exits: `make
    gc` then keeps the shards a running training reads (`kept (in use)`) even once a raw file changed and the key
    became unreachable. DataLoader workers inherit the descriptor; a key already held here is not locked again."""
    from pipeline.units import UnitLocks, hold_run

    if pack.dirs.lock not in _HELD_RUNS:
        _HELD_RUNS[pack.dirs.lock] = hold_run(UnitLocks(pack.dirs.lock))


def find_pack_sources(
    configs_dir: Path | str, mix: str, cache_root: str, overrides: list[str], val_sequences: int
) -> list[PackSource]:
    """Locate every mix dataset's finished `pack` output by recomputing its cache key from the current configs.

    Args:
        configs_dir: the configs folder (holding prepare.yaml and mixes/).
        mix: mix name (configs/mixes/<mix>.yaml).
        cache_root: the cache folder `make prepare-data` wrote to.
        overrides: extra prepare overrides (`stages.pack.params.clip_len=4`, ...).
        val_sequences: sequences per dataset held out for validation.

    Raises:
        FileNotFoundError: a dataset's pack output (for the current key) is missing, with the prepare command.
        ValueError: config problems; a dataset with too few sequences to hold `val_sequences` out.
    """
    import pipeline
    from endo3r.backends import WeightsNotFoundError
    from pipeline.keys import HASH_CACHE_NAME, FileHashCache
    from pipeline.plan import load_final, plan_dataset
    from pipeline.store import MANIFEST_NAME

    prep_overrides = [f"mix={mix}", f"cache_root={cache_root}", *overrides]
    # the overrides are the training config's, not a command line the user typed
    cfg = pipeline.compose(Path(configs_dir), prep_overrides, where=f"data.prepare_overrides (with mix={mix})")
    hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=True)
    hint = prepare_hint(mix, [f"cache_root={cache_root}", *overrides], configs_dir)
    sources = []
    for name, ds in cfg.datasets.items():
        if ds.weight <= 0:
            log.info("dataset %s has weight %s in mix %s: skipped", name, ds.weight, mix)
            continue
        try:
            plan = plan_dataset(cfg, ds, hashes)
        except WeightsNotFoundError as e:
            # planning asks for the stages' weights: a prepare that ran without them had other overrides
            raise FileNotFoundError(
                f"{e}; if make prepare-data ran with other stage settings (e.g. "
                "stages.video_depth.params.backend=none), give training the same ones: data.prepare_overrides=[...]"
            ) from e
        except FileNotFoundError as e:  # raw data absent (or a synthetic root not rendered yet): prepare comes first
            raise FileNotFoundError(f"{e}; prepare the training data first: {hint}") from e
        if "pack" not in plan.stages:
            from endo3r.data.check import dataset_yaml_path

            raise ValueError(
                f"{dataset_yaml_path(name, cfg.configs_dir)}: its stages {ds.stages} do not include 'pack'"
            )
        pack = plan.stages["pack"]
        _hold_while_training(pack)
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
        # Units cut from one video (Endomapper's segments between unregistered frames: pack info `video`) are held
        # out together: a segment validating while its neighbours of the same footage train would leak.
        video_of = {uid: str(records[uid].info.get("video", uid)) for uid in unit_ids}
        videos = sorted(set(video_of.values()))
        if val_sequences and val_sequences >= len(videos):
            raise ValueError(
                f"config key data.val_sequences={val_sequences}: dataset {name!r} has only {len(videos)} "
                "sequence(s); at least one must remain for training (set data.val_sequences=0 to disable validation)"
            )
        held_out = set(videos[len(videos) - val_sequences :]) if val_sequences else set()
        train_urls, val_urls, sizes, samples = [], [], {}, {}
        flags, depth_sources = dict.fromkeys(SUP_FLAGS, False), set()
        for uid in unit_ids:
            trains = video_of[uid] not in held_out
            unit_flags = _unit_supervision(records[uid].info, uid, manifest_path, hint)
            file_bytes = {f.path: int(f.bytes) for f in records[uid].files}
            shards = records[uid].info.get("shards")
            if not isinstance(shards, list):
                raise ValueError(f"{manifest_path}: units[{uid!r}].info.shards is missing (expected a list)")
            for j, s in enumerate(shards):
                if not isinstance(s, dict) or not isinstance(s.get("shard"), str):
                    raise ValueError(
                        f"{manifest_path}: units[{uid!r}].info.shards[{j}] is {s!r}, expected a mapping with the "
                        f"shard's file name under 'shard'; rerun: {hint}"
                    )
                path = final / uid / s["shard"]
                if not path.is_file():
                    raise FileNotFoundError(f"{manifest_path}: lists shard {path}, which does not exist; rerun: {hint}")
                n = _clip_count(s.get("samples"))
                if n is None:
                    raise ValueError(
                        f"{manifest_path}: units[{uid!r}].info.shards[{j}] (shard {path}) has "
                        f"samples={s.get('samples')!r}, "
                        f"expected its clip count (an integer >= 0); rerun: {hint}"
                    )
                (train_urls if trains else val_urls).append(str(path))
                if s["shard"] in file_bytes:
                    sizes[str(path)] = file_bytes[s["shard"]]
                samples[str(path)] = n
                if trains and n:  # only clips the training mix can draw count
                    flags = {f: flags[f] or unit_flags[f] for f in SUP_FLAGS}
                    depth_sources.add(str(records[uid].info.get("depth_source", "none")))
        rect = plan.stages.get("rectify")
        size_hw = (int(rect.params.height), int(rect.params.width)) if rect is not None else None
        video_depth = plan.stages.get("video_depth")
        supervision = PackSupervision(
            flags=flags,
            allowed={f: bool(getattr(pack.params.supervision, f)) for f in SUP_FLAGS},
            depth_sources=tuple(sorted(depth_sources)),
            video_depth=str(video_depth.params.backend) if video_depth is not None else None,
            stereo="stereo_depth" in plan.stages,
            manifest=str(manifest_path),
        )
        source = PackSource(name, ds.weight, train_urls, val_urls, samples, sizes, size_hw, supervision)
        if source.train_samples == 0:
            raise ValueError(f"{manifest_path}: the training sequences of {name!r} hold no clips")
        sources.append(source)
    if not sources:
        raise ValueError(f"{cfg.configs_dir / 'mixes' / mix}.yaml: no dataset has a positive weight")
    return sources


# ---- sample conversion and collation ------------------------------------------------------------------------


def _array(sample: dict, field_name: str, dtype, shape: tuple[int, ...], where: str) -> np.ndarray | None:
    if field_name not in sample:
        return None
    a = np.asarray(sample[field_name])
    if a.shape != shape:
        raise ValueError(f"{where}: field {field_name} has shape {a.shape}, expected {shape}")
    return a.astype(dtype, copy=False)


def _finite_label(
    label: np.ndarray | None, valid: np.ndarray | None, shape: tuple[int, ...], vector: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(values, validity) of one stored label: zeros and all-invalid where the clip has none (`shape`); else its
    non-finite pixels invalid and zeroed (labels stored as float16 may hold inf/NaN: a masked-out pixel must never
    leak a NaN into a loss through 0 * NaN), finite values as stored, valid or not. `vector`: the last axis holds one
    pixel's components (flow), finite only if all are; `valid` None: every finite pixel is valid."""
    pixel_shape = shape[:-1] if vector else shape
    if label is None:
        return np.zeros(shape, np.float32), np.zeros(pixel_shape, bool)
    finite = np.isfinite(label).all(-1) if vector else np.isfinite(label)
    values = np.where(finite[..., None] if vector else finite, label, 0.0).astype(np.float32)
    return values, finite & (valid if valid is not None else True)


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

    depth, depth_valid = _finite_label(depth, None if depth is None else depth > 0, (T, H, W))
    flow, flow_valid = _finite_label(flow, flow_valid, (T - 1, H, W, 2), vector=True)
    pseudo, pseudo_valid = _finite_label(pseudo, pseudo_valid, (T, H, W))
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


def reverse_sample(sample: dict) -> dict:
    """The decoded `pack` sample of a clip's frames in reverse order (see the module docstring).

    Args:
        sample: one decoded webdataset sample (`rgb.npy` (T,H,W,3), `flow_fwd.npy` / `flow_bwd.npy` (T-1,H,W,2),
            ..., `meta.json`), as `pack` writes it.

    Returns:
        A new sample (the input is not modified) with every array re-ordered, `meta.json` a dict with `frames`
        reversed and `reversed` toggled (true for a clip drawn backwards; reversing twice gives the clip back).

    Raises:
        ValueError: naming the sample, for a missing `rgb.npy` / `meta.json`, a pair field without its partner
            (forward flow without the backward flow, say), a field of the wrong length, or a field this function
            has no rule for (so a new `pack` field can never go unreversed silently).
    """
    where = f"sample {sample.get('__key__')!r} ({sample.get('__url__')})"
    if "rgb.npy" not in sample or "meta.json" not in sample:
        raise ValueError(f"{where}: reversal needs rgb.npy and meta.json, has {sorted(k for k in sample if '.' in k)}")
    T = int(np.shape(sample["rgb.npy"])[0])
    pair_names = {name for pair in REVERSE_PAIRS for name in pair}
    known = set(REVERSE_PER_FRAME) | pair_names | set(REVERSE_UNCHANGED) | {"meta.json"}
    unknown = sorted(k for k in sample if not k.startswith("__") and k not in known)
    if unknown:
        raise MissingReversalRule(
            f"{where}: no reversal rule for field(s) {unknown} (endo3r.training.data.REVERSE_*); "
            "set data.reverse_prob=0 or add the rule"
        )
    out = {k: v for k, v in sample.items() if k.startswith("__") or k in REVERSE_UNCHANGED}
    for name in REVERSE_PER_FRAME:
        if name in sample:
            a = np.asarray(sample[name])
            if a.ndim == 0 or a.shape[0] != T:
                raise ValueError(f"{where}: field {name} has shape {a.shape}, expected {T} frames first")
            out[name] = np.ascontiguousarray(a[::-1])
    for fwd, bwd in REVERSE_PAIRS:
        present = [n for n in (fwd, bwd) if n in sample]
        if len(present) == 1:
            missing = bwd if present == [fwd] else fwd
            raise ValueError(
                f"{where}: has {present[0]} but not {missing}; a reversed clip needs both directions "
                "(repack the dataset or set data.reverse_prob=0)"
            )
        for name in present:
            a = np.asarray(sample[name])
            if a.ndim == 0 or a.shape[0] != T - 1:
                raise ValueError(f"{where}: field {name} has shape {a.shape}, expected {T - 1} frame pairs first")
        if present:
            # new pair t = old frames (T-1-t -> T-2-t): the old backward entry T-2-t, on the new source frame's grid
            out[fwd] = np.ascontiguousarray(np.asarray(sample[bwd])[::-1])
            out[bwd] = np.ascontiguousarray(np.asarray(sample[fwd])[::-1])
    meta = sample["meta.json"]
    meta = dict(json.loads(meta) if isinstance(meta, bytes | str) else meta)
    if "frames" in meta:
        meta["frames"] = list(meta["frames"])[::-1]
    meta["reversed"] = not bool(meta.get("reversed", False))
    out["meta.json"] = meta
    return out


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


def _make_seed(*parts: int | str) -> int:
    return int.from_bytes(hashlib.sha256(repr(parts).encode()).digest()[:8], "little")


def clip_id(meta: dict) -> str:
    """`dataset/sequence/first frame` of a clip's meta: names one stored clip across the whole mix, whichever
    direction it was drawn in (a reversed clip's stored first frame is its last)."""
    frames = meta.get("frames") or [None]
    return f"{meta.get('dataset')}/{meta.get('sequence')}/{frames[-1] if meta.get('reversed') else frames[0]}"


def _worker() -> tuple[int, int]:
    """(worker id, number of workers) of the DataLoader worker running this code; (0, 1) in the main process."""
    info = torch.utils.data.get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


def _buffer_shuffle(items: Iterator, size: int, rng: random.Random) -> Iterator:
    """Shuffle a stream through a buffer of `size` items, drawing from `rng`."""
    buf: list = []
    for item in items:
        if len(buf) < size:
            buf.append(item)
            continue
        i = rng.randrange(size)
        buf[i], item = item, buf[i]
        yield item
    rng.shuffle(buf)
    yield from buf


def _describe(exn: BaseException) -> str:
    """What went wrong, in one line, without the stream objects webdataset appends to the exception's args."""
    from webdataset.autodecode import DecodingError

    if isinstance(exn, DecodingError):
        cause = exn.__cause__ or exn.__context__
        return f"field {exn.k!r} of sample {exn.key!r} does not decode ({type(cause).__name__}: {cause})"
    head = exn.args[0] if exn.args else ""
    if isinstance(head, str) and " @ <" in head:  # tar_file_iterator appends " @ <the file object's repr>"
        head = head.split(" @ <", 1)[0]
    return f"{type(exn).__name__}: {head}"


class BadShardBudget:
    """Counts the distinct bad shards one pipeline meets; webdataset exception handlers and skipping stages.

    Each shard is reported once (a WARNING), however often it is drawn or fails; once more than `max_bad`
    distinct shards were bad, or every shard of a resampled dataset is, a `DataError` lists them all.

    Args:
        max_bad: `data.max_bad_shards`.
        what: the pipeline, for the messages ("training", "validation of <dataset>").
        sizes: shard path -> size in bytes from the pack manifest (a shard of another size is bad, unread).
        pools: dataset id -> its shard paths, for the resampled streams that would wait forever if all were bad.
    """

    def __init__(
        self,
        max_bad: int,
        what: str,
        sizes: dict[str, int] | None = None,
        pools: dict[str, list[str]] | None = None,
    ):
        self.max_bad = check_max_bad_shards(max_bad)
        self.what = what
        self.sizes = dict(sizes or {})
        self.pools = {name: set(urls) for name, urls in (pools or {}).items()}
        self.bad: dict[str, str] = {}  # bad shard path -> its first fault, in the order they were met

    def _message(self, headline: str) -> str:
        listed = "\n".join(f"  {url}: {why}" for url, why in self.bad.items())
        return (
            f"{headline}:\n{listed}\nset {BAD_SHARDS_KEY}=N (now {self.max_bad}) to skip up to N bad shards per "
            "pipeline (training; each dataset's validation) and DataLoader worker, or remake the shards (copy the "
            "cache again, or delete the pack output and rerun make prepare-data)"
        )

    def record(self, url: str | None, why: str, exn: BaseException | None = None) -> None:
        """Note that shard `url` is bad because `why`: warn the first time, raise past the budget.

        Raises:
            DataError: more than `max_bad` distinct bad shards, or every shard of a resampled dataset bad.
        """
        url = str(url) if url else "<unknown shard>"
        if url in self.bad:
            return
        self.bad[url] = why
        if len(self.bad) > self.max_bad:
            raise DataError(
                self._message(f"{self.what}: {len(self.bad)} bad shard(s), more than {BAD_SHARDS_KEY}={self.max_bad}")
            ) from exn
        for name, pool in self.pools.items():
            if url in pool and pool.issubset(self.bad):
                raise DataError(
                    self._message(f"{self.what}: every shard of dataset {name!r} it reads is bad, nothing left")
                ) from exn
        n, key = len(self.bad), BAD_SHARDS_KEY
        log.warning("%s: skipping bad shard %s (%d of %s=%d): %s", self.what, url, n, key, self.max_bad, why)

    def size_fault(self, url: str) -> str | None:
        """Why shard `url` is bad by its size alone (unreadable, or not the size the pack manifest records), or
        None (also when the manifest records no size for it). Reads only the file's metadata."""
        expected = self.sizes.get(url)
        if expected is None:
            return None
        try:
            size = os.path.getsize(url)
        except OSError as exn:
            return f"cannot be read ({exn})"
        return None if size == expected else f"is {size} bytes, the pack manifest records {expected} (truncated?)"

    def restrict_pool(self, name: str, urls: Iterable[str]) -> None:
        """Judge "every shard of dataset `name` bad" on `urls` alone: a DataLoader worker's share of the shards, since
        no worker sees the others'. An empty share leaves the pools as they are."""
        urls = set(urls)
        if urls:
            self.pools = {name: urls}

    def read(self, urls: Iterable[dict]) -> Iterator[dict]:
        """webdataset stage: `{"url": ...}` items -> the shards' grouped (undecoded) samples, bad shards skipped."""
        return _ShardReader(self).samples(urls)

    def on_decode_error(self, exn: Exception) -> bool:
        """`handler=` of `webdataset.decode`: count the sample's shard (its `DecodingError` names it), skip it."""
        if isinstance(exn, DataError):  # our own verdict, passing through a handler further up the chain
            exn.args = exn.args[:1]
            raise exn
        self.record(getattr(exn, "url", None), _describe(exn), exn)
        return True

    def convert(self, sample: dict, reverse: bool = False) -> dict[str, Any] | None:
        """`sample_to_contract` (of the reversed clip when `reverse`), or None for a sample it rejects (counted)."""
        try:
            return sample_to_contract(reverse_sample(sample) if reverse else sample)
        except MissingReversalRule:
            raise  # a field the code has no rule for is the code's gap, not a bad shard: never skipped
        except ValueError as exn:
            self.record(sample.get("__url__"), str(exn), exn)
            return None


class _ShardReader:
    """One tar stream of a `BadShardBudget`: knows which shard it is reading, so it can blame a tar fault on it.

    The tar stages of webdataset report a fault without a reliable url (the grouper appends None), but they read
    one shard at a time, so the shard this reader last let through is the one at fault.
    """

    def __init__(self, budget: BadShardBudget):
        self.budget = budget
        self.current: str | None = None
        # shards that broke off since the last sample went out: the one sample the grouper still held may be
        # incomplete (a set: the next shard can fail before yielding a member, and the held sample is still A's)
        self.cut: set[str] = set()

    def shards(self, urls: Iterable[dict]) -> Iterator[dict]:
        """Pass the shard items on, skipping (and counting) the ones whose size is not the manifest's."""
        for item in urls:
            url = item["url"]
            self.current = url
            fault = self.budget.size_fault(url)
            if fault is not None:
                self.budget.record(url, fault)
                continue
            yield item

    def on_error(self, exn: Exception) -> bool:
        """`handler=` of `webdataset.tarfile_to_samples`: count the current shard, go on with the next one."""
        if isinstance(exn, DataError):
            # the tar stages nest (the shard expander catches what the member iterator's handler raised): a verdict
            # of this budget must pass through the outer handler, not count as a new fault; the expander appended
            # its stream and url to the args on the way, which would garble the message
            exn.args = exn.args[:1]
            raise exn
        if self.current is not None:
            self.cut.add(self.current)
        self.budget.record(self.current, _describe(exn), exn)
        return True

    def complete(self, samples: Iterable[dict]) -> Iterator[dict]:
        """Drop the sample the grouper still held when its shard broke off (it is yielded after the fault)."""
        for sample in samples:
            if self.cut:
                cut, self.cut = self.cut, set()
                if sample.get("__url__") in cut:
                    continue
            yield sample

    def samples(self, urls: Iterable[dict]) -> Iterator[dict]:
        """The grouped samples of the shards `urls` names."""
        import webdataset as wds

        return self.complete(wds.tarfile_to_samples(handler=self.on_error)(self.shards(urls)))


def check_shard_sizes(sources: list[PackSource], max_bad: int) -> list[str]:
    """Compare every shard's size with the pack manifest's before training starts (metadata only, no reading).

    A truncated copy of the cache is then reported at once rather than hours in, when a worker first draws it.
    Counted per pipeline as at run time (the training shards of all datasets together, the validation shards of
    each dataset apart) but over all DataLoader workers at once, so stricter than the workers, each of which meets
    only its share of the validation shards. Within the budget the bad shards are warned about here and skipped by
    the workers as they meet them.

    Args:
        sources: the datasets' shards (`find_pack_sources`).
        max_bad: `data.max_bad_shards`.

    Returns:
        The bad shard paths.

    Raises:
        DataError: more than `max_bad` bad shards in one pipeline (listing them), or every training or every
            validation shard of a dataset bad.
    """
    sizes = {url: n for s in sources for url, n in s.shard_bytes.items()}
    where = "(shard sizes checked before training)"
    budgets = [
        (BadShardBudget(max_bad, f"training {where}", sizes, {s.name: list(s.train_urls) for s in sources}),
         [u for s in sources for u in s.train_urls]),
        *((BadShardBudget(max_bad, f"validation of {s.name} {where}", sizes, {s.name: list(s.val_urls)}),
           list(s.val_urls)) for s in sources if s.val_urls),
    ]  # fmt: skip
    bad: list[str] = []
    for budget, urls in budgets:
        for url in urls:
            fault = budget.size_fault(url)
            if fault is not None:
                budget.record(url, fault)
        bad += list(budget.bad)
    return bad


def check_trainable(sources: list[PackSource], weights: dict[str, float], mix_file: Path | str) -> list[str]:
    """Warn about each dataset of the mix that no enabled loss term can train; refuse a mix of only such datasets.

    A dataset whose every training clip has the supervision flag off for every term with a positive weight still
    takes its share of the mix's draws, and each batch of it has a loss of 0: the run spends that share training
    nothing, which otherwise shows only as flat curves much later. Read from the pack manifests
    (`PackSource.supervision`), so before any shard is opened; a source without that record is passed over. The
    warnings are logged on global rank 0 only (Lightning's `rank_zero_only.rank`, which the launcher's environment
    sets: the trainer does not exist yet), so a DDP run says them once; the error is raised on every rank, so
    each stops.

    Args:
        sources: the datasets' shards (`find_pack_sources`).
        weights: the enabled loss terms and their (positive) weights, e.g. {"conf": 1.0}.
        mix_file: the mix yaml (named as the place to leave a dataset out).

    Returns:
        The ids of the datasets warned about (on rank 0; the same ids on the other ranks, which log nothing).

    Raises:
        ValueError: no dataset can be trained, naming each with what would make it trainable.
    """
    from lightning.pytorch.utilities import rank_zero_only

    from endo3r.losses.criterion import TERMS

    total = float(sum(s.weight for s in sources))
    enabled = ", ".join(f"loss.weights.{t}={w:g}" for t, w in weights.items())
    messages: dict[str, str] = {}
    for s in sources:
        sup = s.supervision
        if sup is None or any(sup.flags.get(t, False) for t in weights):
            continue
        have = [t for t in TERMS if sup.flags.get(t, False)]
        fixes = [f"enable loss.weights.{t} (its clips have {t} labels)" for t in have]
        fixes += [sup.missing(t) for t in weights]
        # a prepare override the training does not repeat would make it look for shards of another cache key
        where = (
            " (a stages.* setting goes into the dataset yaml's params, or into both make prepare-data's overrides "
            "and data.prepare_overrides)"
            if any("stages." in f for f in fixes)
            else ""
        )
        carry = f"only {', '.join(have)} supervision" if have else "no supervision"
        messages[s.name] = (
            f"dataset {s.name} (mix weight {s.weight:g}, {s.weight / total:.0%} of the clips drawn) trains nothing: "
            f"its training clips carry {carry} (pack manifest {sup.manifest}), for none of the enabled loss terms "
            f"({enabled}), so each of its batches has a loss of 0. To train on it: {'; '.join(fixes)}{where}"
        )
    if sources and len(messages) == len(sources):
        raise ValueError(
            f"no dataset of the mix can be trained by the enabled loss terms ({enabled}): every batch would have a "
            "loss of 0.\n  " + "\n  ".join(messages.values())
        )
    if rank_zero_only.rank == 0:
        for text in messages.values():
            log.warning("%s; or leave it out of the mix (weight 0 in %s)", text, mix_file)
    return list(messages)


def _resampled_samples(
    urls: list[str],
    shuffle: int,
    rng: random.Random,
    budget: BadShardBudget | None = None,
    shuffle_rng: random.Random | None = None,
) -> Iterator[dict]:
    """An endless stream of one dataset's decoded samples: shards drawn with replacement, buffer-shuffled.

    Args:
        urls: the dataset's shard paths.
        shuffle: shuffle buffer size (0 = none).
        rng: draws the shards.
        budget: skips and counts bad shards (None: a budget of 0).
        shuffle_rng: draws the shuffle buffer (None: `rng`); its own stream keeps the shard draws independent of
            how many samples a (bad) shard yields.
    """
    import webdataset as wds

    budget = budget if budget is not None else BadShardBudget(0, "training")
    shards = ({"url": rng.choice(urls)} for _ in itertools.count())
    samples = budget.read(shards)
    if shuffle > 0:
        samples = _buffer_shuffle(samples, shuffle, shuffle_rng if shuffle_rng is not None else rng)
    yield from wds.decode(handler=budget.on_decode_error)(samples)


class SeededMix(IterableDataset):
    """Endless mix of the datasets' resampled clip streams, drawn per dataset with probability `probs`.

    Every random draw (which dataset, which shard, the shuffle buffer, which clips are reversed) comes from
    generators seeded with (seed, rank, DataLoader worker, epoch, start step) when the iteration starts, so: every
    rank and worker draws its own stream, the same rank and worker reproduce theirs, and `set_epoch` changes them
    between epochs and on a mid-epoch resume. No global RNG is touched. The reversal stream draws one number per
    yielded clip whatever `reverse_prob` is, so the clips drawn never depend on it.

    Args:
        sources: the datasets (their `train_urls`).
        probs: mixing probability per source (summing to 1).
        shuffle: sample shuffle buffer per dataset (0 = none).
        seed: base seed (`data.seed`).
        rank: global rank of this process (DDP); 0 without DDP.
        reverse_prob: probability that a clip is reversed (`data.reverse_prob`).
        max_bad_shards: bad shards to skip (`data.max_bad_shards`); counted afresh by every iteration, so per
            DataLoader worker and epoch.
    """

    def __init__(
        self,
        sources: list[PackSource],
        probs: list[float],
        shuffle: int,
        seed: int,
        rank: int = 0,
        reverse_prob: float = 0.0,
        max_bad_shards: int = 0,
    ):
        super().__init__()
        if len(sources) != len(probs) or not sources:
            raise ValueError(f"SeededMix: {len(sources)} sources but {len(probs)} probabilities")
        self.reverse_prob = check_reverse_prob(reverse_prob)
        self.urls = [list(s.train_urls) for s in sources]
        self.names = [s.name for s in sources]
        self.shard_bytes = {url: n for s in sources for url, n in s.shard_bytes.items()}
        self.max_bad_shards = check_max_bad_shards(max_bad_shards)
        self.cum = list(itertools.accumulate(probs))
        self.shuffle = shuffle
        self.seed = seed
        self.rank = rank
        self.epoch = 0
        self.start_step = 0

    def set_epoch(self, epoch: int, start_step: int = 0) -> None:
        """Epoch (and the global step the epoch's iteration starts from) entering the seeds of the next iteration."""
        self.epoch, self.start_step = int(epoch), int(start_step)

    def stream_seed(self, what: str, worker: int) -> int:
        """Seed of one random stream ("mix" or a dataset name) of `worker` in the current epoch."""
        return _make_seed(self.seed, what, self.rank, worker, self.epoch, self.start_step)

    def __iter__(self) -> Iterator[dict]:
        worker, _ = _worker()
        where = f"training (rank {self.rank}, worker {worker}, epoch {self.epoch})"
        budget = BadShardBudget(
            self.max_bad_shards, where, self.shard_bytes, dict(zip(self.names, self.urls, strict=True))
        )
        streams = [
            _resampled_samples(
                urls,
                self.shuffle,
                random.Random(self.stream_seed(name, worker)),
                budget,
                random.Random(self.stream_seed(SHUFFLE_STREAM.format(name), worker)),
            )
            for name, urls in zip(self.names, self.urls, strict=True)
        ]
        rng = random.Random(self.stream_seed("mix", worker))
        flip = random.Random(self.stream_seed(REVERSE_STREAM, worker))
        last = len(streams) - 1
        while True:
            u = rng.random()
            # the last index also takes rounding of the cumulative sum just below 1
            i = next((k for k, c in enumerate(self.cum) if u < c), last)
            reverse = flip.random() < self.reverse_prob
            # a rejected sample is replaced from the same dataset with the same draws, so the mix and the reversals
            # of the clips that follow stay as they would be without it
            item = None
            while item is None:
                item = budget.convert(next(streams[i]), reverse)
            yield item


class EpochBatches(IterableDataset):
    """Collated batches of a `SeededMix`, exactly `n_batches` per epoch and rank, shared out over the workers.

    Every rank yields the same number of batches, so no DDP rank waits for another at the end of an epoch. An
    epoch resumed part-way (`first_batch` > 0) yields only the `n_batches - first_batch` it has left.
    """

    def __init__(self, mix: SeededMix, batch_size: int, n_batches: int):
        super().__init__()
        self.mix, self.batch_size, self.n_batches = mix, batch_size, n_batches
        self.first_batch = 0

    def left(self) -> int:
        """Batches the current epoch's iteration yields."""
        return max(0, self.n_batches - self.first_batch)

    def worker_share(self, worker: int, num_workers: int) -> int:
        """Batches worker `worker` of `num_workers` yields (the shares add up to `left()`)."""
        left = self.left()
        return left // num_workers + (1 if worker < left % num_workers else 0)

    def __iter__(self) -> Iterator[dict]:
        clips = iter(self.mix)
        for _ in range(self.worker_share(*_worker())):
            yield collate([next(clips) for _ in range(self.batch_size)])


def train_pipeline(sources: list[PackSource], cfg: DataConfig, rank: int = 0) -> EpochBatches:
    """The training IterableDataset of one rank: mixed, batched (collated), `samples_per_epoch // batch_size` long.

    Args:
        sources: from `find_pack_sources`.
        cfg: the data config.
        rank: global rank of this process (DDP); every rank draws its own stream.

    Returns:
        The dataset to load (its `SeededMix`, which `set_epoch` reseeds, is its `mix`).
    """
    weights = [s.weight for s in sources]
    total = float(sum(weights))
    probs = [w / total for w in weights]
    mix = SeededMix(sources, probs, cfg.shuffle_buffer, cfg.seed, rank, cfg.reverse_prob, cfg.max_bad_shards)
    return EpochBatches(mix, cfg.batch_size, max(1, cfg.samples_per_epoch // cfg.batch_size))


def val_plan(source: PackSource, batch_size: int, val_batches: int) -> list[tuple[str, int | None]]:
    """Which held-out shards one dataset's validation reads, and at most how many batches of each.

    The batches are those of the shards in order, each shard batched on its own, cut after `val_batches` in all:
    fixed by the shards and their manifest clip counts alone, so any DataLoader worker can read any shard and the
    set is the same for every `data.num_workers`.

    Returns:
        (shard path, batch cap or None for all) per shard that contributes.

    Raises:
        ValueError: a held-out shard without a clip count (`PackSource.samples_of`), naming it.
    """
    if val_batches <= 0:
        return [(url, None) for url in source.val_urls]
    plan, left = [], val_batches
    for url in source.val_urls:
        if left <= 0:
            break
        n = min(left, -(-source.samples_of(url) // batch_size))
        if n > 0:
            plan.append((url, n))
            left -= n
    return plan


class ValidationShards(IterableDataset):
    """One dataset's validation batches: its held-out shards in order, each batched on its own, at most
    `val_batches` in all (`val_plan`); the planned shards are dealt out round-robin over the DataLoader workers.

    Args:
        source: the dataset's shards.
        cfg: the data config (batch_size, val_batches, max_bad_shards).
    """

    def __init__(self, source: PackSource, cfg: DataConfig):
        super().__init__()
        self.name = source.name
        self.batch_size = cfg.batch_size
        self.shards = val_plan(source, cfg.batch_size, cfg.val_batches)
        self.budget = BadShardBudget(cfg.max_bad_shards, f"validation of {source.name}", source.shard_bytes)

    def max_workers(self) -> int:
        """DataLoader workers that get a share (more would start, read nothing and stop)."""
        return len(self.shards)

    def _batches(self, url: str) -> Iterator[dict]:
        """The batches of one shard (bad shards and samples skipped within the budget)."""
        import webdataset as wds

        samples = self.budget.read(iter([{"url": url}]))
        decoded = wds.decode(handler=self.budget.on_decode_error)(samples)
        items = (item for item in map(self.budget.convert, decoded) if item is not None)
        return wds.batched(self.batch_size, collation_fn=collate, partial=True)(items)

    def __iter__(self) -> Iterator[dict]:
        worker, n = _worker()
        mine = self.shards[worker::n]
        self.budget.restrict_pool(self.name, (url for url, _ in mine))
        for url, cap in mine:
            yield from itertools.islice(self._batches(url), cap)


def val_pipeline(source: PackSource, cfg: DataConfig) -> ValidationShards:
    """One dataset's validation IterableDataset: its held-out shards in order, batched, at most `val_batches`.

    Never reversed (`data.reverse_prob` is a training augmentation): validation scores the clips as recorded.

    Not split by node: every DDP rank validates on the same batches, so each rank runs the same number of
    validation steps (no collective can wait on a rank without data) and rank 0's logged metrics cover the whole
    held-out set, as on one device. The batches do not depend on `data.num_workers` either (`ValidationShards`):
    a batch never spans two shards and the cap is planned per shard from the pack manifest's clip counts, so only
    the order in which the workers deliver them varies, which no mean over the batches sees.

    Bad shards are skipped within `data.max_bad_shards` (see `BadShardBudget`), counted by each worker over the
    lifetime of its copy of the pipeline.
    """
    return ValidationShards(source, cfg)


class WorkerSeed:
    """DataLoader `worker_init_fn`: seeds torch, numpy and random of each worker from (torch's worker seed, rank).

    torch's worker seed is the same on every rank (Lightning seeds all ranks alike); the rank makes any
    augmentation drawn from these generators differ across ranks too.
    """

    def __init__(self, rank: int):
        self.rank = rank

    def __call__(self, worker_id: int) -> None:
        s = _make_seed(torch.initial_seed(), self.rank, worker_id)
        torch.manual_seed(s)
        np.random.seed(s % 2**32)
        random.seed(s)


class Endo3RDataModule(L.LightningDataModule):
    """Training and validation loaders over the `pack` shards of a mix.

    Args:
        mix: mix name (configs/mixes/<mix>.yaml).
        cache_root: cache folder of `make prepare-data`.
        data: the `data:` config (DataConfig or a plain dict of its fields).
        configs_dir: the configs folder; None = `endo3r.paths.configs_dir()` (not the working directory's).
        rank: global rank whose stream to draw (default: the trainer's `global_rank`, 0 without a trainer).
    """

    def __init__(
        self,
        mix: str,
        cache_root: str,
        data: DataConfig | dict,
        configs_dir: Path | str | None = None,
        rank: int | None = None,
    ):
        super().__init__()
        self.mix = mix
        self.cache_root = str(cache_root)
        self.cfg = data if isinstance(data, DataConfig) else DataConfig(**data)
        if rank is not None and rank < 0:
            raise ValueError(f"Endo3RDataModule: rank must be >= 0, got {rank}")
        self.configs_dir = paths.resolve_configs_dir(configs_dir)
        self.rank = rank
        self.sources: list[PackSource] | None = None
        self._train: EpochBatches | None = None

    def setup(self, stage: str | None = None) -> None:
        """Find the shards (fails fast with the prepare command when a dataset's pack output is missing)."""
        if self.sources is None:
            self.sources = find_pack_sources(
                self.configs_dir, self.mix, self.cache_root, list(self.cfg.prepare_overrides), self.cfg.val_sequences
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
            check_shard_sizes(self.sources, self.cfg.max_bad_shards)

    @property
    def global_rank(self) -> int:
        """The rank whose stream this module draws (see the `rank` argument)."""
        if self.rank is not None:
            return self.rank
        return int(self.trainer.global_rank) if self.trainer is not None else 0

    @property
    def val_names(self) -> list[str]:
        """Dataset ids of the validation loaders, in dataloader_idx order."""
        self.setup()
        return [s.name for s in self.sources if s.val_urls]

    def set_epoch(self, epoch: int, first_batch: int = 0) -> None:
        """Reseed the training mix for `epoch` (the workers copy it when the epoch's iterator starts), whose
        iteration starts at its batch `first_batch` (> 0 for an epoch resumed part-way: it yields only the rest).

        The trainer's global step enters the seed too, so a run resumed in the middle of an epoch draws new clips
        rather than replaying the ones the epoch began with.
        """
        if self._train is not None:
            step = int(self.trainer.global_step) if self.trainer is not None else 0
            self._train.mix.set_epoch(epoch, step)
            self._train.first_batch = int(first_batch)

    def _loader(self, dataset, num_workers: int | None = None) -> DataLoader:
        return DataLoader(
            dataset,
            batch_size=None,  # the pipeline batches inside each worker
            num_workers=self.cfg.num_workers if num_workers is None else num_workers,
            worker_init_fn=WorkerSeed(self.global_rank),
            persistent_workers=False,  # so each epoch's workers see the new epoch seed
            pin_memory=torch.cuda.is_available(),
        )

    def train_dataloader(self) -> DataLoader:
        """The mixed, resampled training loader of this rank."""
        self.setup()
        dataset = train_pipeline(self.sources, self.cfg, self.global_rank)
        self._train = dataset
        if self.trainer is not None:
            # Lightning builds this loader after restoring a checkpoint and skips on_train_epoch_start (so
            # `EpochSeed`) when it resumes in the middle of an epoch: seed the restored position here
            epoch, first_batch = self.stream_position()
            self.set_epoch(epoch, first_batch)
            log.info(
                "rank %d of %d: training stream seeded from data.seed=%d, epoch %d, step %d; %d batches per epoch%s",
                self.global_rank,
                self.trainer.world_size,
                self.cfg.seed,
                epoch,
                int(self.trainer.global_step),
                dataset.n_batches,
                f" (this one resumed at its batch {first_batch}: {dataset.left()} left)" if first_batch else "",
            )
        return self._loader(dataset)

    def stream_position(self) -> tuple[int, int]:
        """(data epoch, its first batch still to train) of the trainer's next training batch: batch b of the run,
        counted over all its launches, is batch b % n of data epoch b // n (n batches per epoch).

        Lightning's own epoch counter cannot give it: a launch resumed in the middle of an epoch restarts the
        loader's iteration, which at a full epoch would end later than an uninterrupted run's, so every later epoch
        would start at another step with another seed; and a launch that stopped at max_steps mid-epoch counts that
        epoch as finished, so the next launch would number the rest of it as a new one.
        """
        if self.trainer is None or self._train is None:  # no training loader built yet: nothing drawn
            return 0, 0
        n = self._train.n_batches
        # `processed` counts the batches whose training step ran: a checkpoint saved from on_train_batch_end
        # restores its own batch as not completed, and Lightning counts it done on restart
        done = int(self.trainer.fit_loop.epoch_loop.batch_progress.total.processed)
        return done // n, done % n

    def val_dataloader(self) -> list[DataLoader]:
        """One loader per dataset with held-out sequences (empty list when validation is off)."""
        self.setup()
        loaders = []
        for source in self.sources:
            if source.val_urls:
                dataset = val_pipeline(source, self.cfg)
                loaders.append(self._loader(dataset, min(self.cfg.num_workers, dataset.max_workers())))
        return loaders

    def on_after_batch_transfer(self, batch: dict, dataloader_idx: int) -> dict:
        """With `data.log_samples`, append the clips of every batch this rank consumes to its samples file."""
        trainer = self.trainer
        if self.cfg.log_samples and trainer is not None and isinstance(batch, dict) and "meta" in batch:
            stage = "train" if trainer.training else "val"
            path = Path(trainer.default_root_dir) / "samples" / f"rank{self.global_rank}.jsonl"
            path.parent.mkdir(parents=True, exist_ok=True)
            record = {
                "stage": stage,
                "step": int(trainer.global_step),
                "epoch": int(trainer.current_epoch),
                "loader": int(dataloader_idx),
                "clips": [clip_id(m) for m in batch["meta"]],
                "reversed": [bool(m.get("reversed", False)) for m in batch["meta"]],
            }
            with path.open("a") as f:
                f.write(json.dumps(record) + "\n")
        return batch
