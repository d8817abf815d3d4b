"""`python -m endo3r.training.train mix=<mix> exp=<exp> [key=value ...]` (or `make train MIX=... EXP=...`).

Config layers, lowest first: `configs/train/default.yaml`, then `configs/train/<exp>.yaml` when that file exists
(an experiment overlay, e.g. `exp=debug`), then the command line; the layers used are logged (`recipe: ...`). An
`exp=` without a recipe file is a free run name, warned about with the recipes there and a "did you mean". Every
key is checked against `TrainConfig`, so a misspelt one fails at once with the valid keys. The model structure
comes from `configs/model/<model>.yaml`; a ViT-L model that `trainer.accelerator=auto` would put on the CPU stops
with an error (`trainer.accelerator=cpu` trains it there anyway, with a warning).

The run folder `run_dir` (default `runs/<mix>/<exp>`) is fixed, so rerunning the same command resumes from the
newest checkpoint in it (`resume_checkpoint`: the highest global step among `checkpoints/*.ckpt` and SLURM's
`hpc_ckpt_*.ckpt`; a cut-short one is skipped with a warning). No checkpoint is written with NaN / inf weights or
optimiser state (the run stops instead), and a resume refuses one found there (`check_resume_finite`: the message
names the files to move away and the checkpoint a rerun then takes), and a run already at `max_steps` whose newest
checkpoint holds NaN / inf weights is an error, not "nothing to do" (`finished_step`). SIGTERM (a time limit,
scancel, a requeue) stops the run at the end of the current batch with a checkpoint of that step (last.ckpt, with no
extra copy: `callbacks.RunCheckpoint`) and exit status 143; Ctrl-C also saves the step reached (last.ckpt) and exits
130. With webdataset's resampled shards a resumed run is statistically, not bit-for-bit, the same as an
uninterrupted one: the rest of an interrupted epoch draws new clips, and from the next epoch on it trains on the
uninterrupted run's clips (`Endo3RDataModule.stream_position`). A resume keeps the AdamW moments but takes the
optimiser values (`optim.lr`, `min_lr`, `warmup_steps`, `weight_decay`, `betas`, `trainer.max_steps`) from the
current config: the learning rate is the new schedule's at the restored step. The network's principal-point
convention is the checkpoint's, whatever the model YAML says now (`resumed_principal_point`).
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import signal
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from endo3r import paths
from endo3r.model.checkpoint import CheckpointFile, fill_principal_point, read_checkpoint
from endo3r.training.callbacks import RunCheckpoint, nonfinite_resume_message, weights_among
from endo3r.training.data import DataConfig
from endo3r.training.module import LossConfig, OptimConfig, build_criterion

log = logging.getLogger(__name__)

INTERRUPTED_STATUS = 128 + signal.SIGINT
"""Exit status of a run stopped by Ctrl-C (130, as the shell reports a SIGINT death; SIGTERM gives 143)."""


@dataclass
class TrainerConfig:
    """`trainer:` section: Lightning Trainer settings (DDP across GPUs/nodes goes through these)."""

    max_steps: int = 100000
    """Optimiser steps to train for (the cosine schedule spans them)."""
    precision: str = "32-true"
    """Lightning precision: "32-true", "bf16-mixed" or "16-mixed" (the others are refused, see `PRECISIONS`)."""
    accelerator: str = "auto"
    """"cpu", "gpu", "auto"."""
    devices: Any = "auto"
    """Devices per node: an int, a list of ids or "auto"."""
    num_nodes: int = 1
    """Machines (DDP)."""
    strategy: str = "auto"
    """Lightning strategy ("auto", "ddp", "ddp_find_unused_parameters_true")."""
    accumulate_grad_batches: int = 1
    """Batches per optimiser step."""
    gradient_clip_val: float = 1.0
    """Gradient norm clip (Spann3R: 1.0); 0 = off."""
    log_every_n_steps: int = 50
    """Logging interval in training batches."""
    val_check_interval: Any = 2000
    """Training batches between validations (an int; epochs here are only a data-pipeline notion)."""
    num_sanity_val_steps: int = 0
    """Validation batches run before training starts."""
    checkpoint_every_n_steps: int = 1000
    """Optimiser steps between checkpoints (last.ckpt is also written when training ends)."""
    enable_progress_bar: bool = True
    """Show Lightning's progress bar when stdout, where it draws, is a terminal (never into a log, where its redraws
    would be noise: the step lines of `ProgressLog` are there)."""


@dataclass
class TrainConfig:
    """Schema of configs/train/*.yaml."""

    mix: str = "synthetic"
    """configs/mixes/<mix>.yaml: its datasets, their weights and stage params (pack.clip_len, ...)."""
    model: str = "full"
    """configs/model/<model>.yaml: the network structure."""
    exp: str = "default"
    """Run name; configs/train/<exp>.yaml, when it exists, is merged over default.yaml (else a warning)."""
    run_dir: str = "runs/${mix}/${exp}"
    """Fixed output folder (checkpoints, logs, config.yaml); rerunning resumes from it."""
    init_ckpt: str | None = None
    """DUSt3R / MonST3R / Spann3R / Endo3R checkpoint to start a fresh run from (null = random init)."""
    cache_root: str = "cache"
    """Cache folder of `make prepare-data` (same default as configs/prepare.yaml)."""
    configs_dir: str = ""
    """Configs folder used to recompute the pack cache keys ("" = `endo3r.paths.configs_dir()`)."""
    seed: int = 0
    """Global seed (torch, numpy, random; the data pipeline derives its own from data.seed)."""
    model_overrides: list[str] = field(default_factory=list)
    """`key=value` overrides of the model config, as a list: `model_overrides=[enc_depth=1,mem_dropout=0.1]`."""
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    """Lightning Trainer settings."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimiser and schedule."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Criterion weights and options."""
    data: DataConfig = field(default_factory=DataConfig)
    """DataModule settings."""


def _load(path: Path) -> dict:
    try:
        data = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    except Exception as e:  # yaml errors come in several types
        raise ValueError(f"{path}: not valid YAML ({e})") from e
    if data is not None and not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data or {}


def compose(overrides: list[str] | None = None, train_dir: Path | str | None = None) -> TrainConfig:
    """Compose the training config: default.yaml < <exp>.yaml (if present) < `key=value` overrides.

    Args:
        overrides: `key=value` strings (the command line).
        train_dir: the folder holding default.yaml and the <exp>.yaml recipes; None = `configs_dir()/train`.

    Raises:
        ValueError: a malformed override, an unknown key (listing the valid ones, naming the layer), a bad type.
    """
    from pipeline.config import check_keys, config_error_line, parse_overrides

    train_dir = Path(train_dir) if train_dir else paths.configs_dir() / "train"
    cli = parse_overrides(list(overrides or []), resolve=False)
    default_path = train_dir / "default.yaml"
    if not default_path.is_file():
        raise ValueError(f"training config {default_path} does not exist")
    layers = [(str(default_path), _load(default_path))]
    exp = str(cli.get("exp", layers[0][1].get("exp", TrainConfig.exp)))
    exp_path = train_dir / f"{exp}.yaml"
    if exp != "default" and exp_path.is_file():
        layers.append((str(exp_path), _load(exp_path)))
    layers.append(("command line", cli))
    recipe = [_shown(Path(where)) for where, _ in layers[:-1]]
    log.info("recipe: %s%s", " + ".join(recipe), f" + command line ({', '.join(sorted(_flatten(cli)))})" if cli else "")
    cfg = OmegaConf.structured(TrainConfig)
    for where, layer in layers:
        check_keys(layer, TrainConfig, where, key_value_lists=True)
        try:
            cfg = OmegaConf.merge(cfg, layer)
        except OmegaConfBaseException as e:
            raise ValueError(f"{where}: {type(e).__name__}: {config_error_line(e, layer)}") from e
    try:
        out: TrainConfig = OmegaConf.to_object(cfg)
    except OmegaConfBaseException as e:
        raise ValueError(f"training config: {type(e).__name__}: {config_error_line(e)}") from e
    check_trainer(out.trainer)
    if exp != "default" and not exp_path.is_file():
        log.warning("%s", missing_recipe_message(out, exp_path))
    return out


def _shown(path: Path) -> str:
    """`path` relative to the working folder when it lies inside it (as the user typed the recipe), else absolute."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def missing_recipe_message(cfg: TrainConfig, exp_path: Path) -> str:
    """The warning for an `exp=` that names no recipe file.

    A free run name is documented (`make train MIX=hybrid EXP=base`, and make's `EXP` defaults to `MIX`), so it is not
    an error; but a misspelt recipe (`EXP=debgu`) would otherwise train default.yaml's full recipe in silence.

    Args:
        cfg: the composed config (its values are quoted, so the user sees what the run will be).
        exp_path: the recipe file `exp=` would have named.

    Returns:
        One message naming the missing file, what the run gets instead, the recipes there and the closest matches.
    """
    exp = exp_path.stem
    recipes = sorted(p.stem for p in exp_path.parent.glob("*.yaml") if p.stem != "default")
    close = difflib.get_close_matches(exp, recipes, n=3, cutoff=0.6)
    t = cfg.trainer
    parts = [
        f"exp={exp}: {_shown(exp_path)} does not exist; using {_shown(exp_path.parent / 'default.yaml')} only "
        f"(model={cfg.model}, trainer.max_steps={t.max_steps}, trainer.accelerator={t.accelerator}, "
        f"data.num_workers={cfg.data.num_workers}) under the run name '{exp}' in {cfg.run_dir}",
        f"recipes there: {', '.join(recipes) if recipes else 'none'}",
    ]
    if exp == cfg.mix:
        parts.append("`make train` names the run after MIX when EXP is not given (was EXP misspelt?)")
    if close:
        parts.append(f"did you mean {' or '.join(f'exp={c}' for c in close)}?")
    return "; ".join(parts)


def accelerator_found() -> str:
    """What Lightning's `accelerator="auto"` picks on this machine: "gpu" (CUDA / MPS), "tpu" (XLA) or "cpu"."""
    from lightning.pytorch.accelerators import CUDAAccelerator, MPSAccelerator, XLAAccelerator

    if XLAAccelerator.is_available():
        return "tpu"
    return "gpu" if CUDAAccelerator.is_available() or MPSAccelerator.is_available() else "cpu"


def check_model_fits_accelerator(cfg: TrainConfig, model_cfg: dict, found: str | None = None) -> None:
    """Stop a ViT-L model from training on a CPU nobody chose; warn when the CPU was chosen.

    Error vs warning: `trainer.accelerator=auto` falling back to the CPU with the full model is what a misspelt
    `EXP=` gives on a laptop (default.yaml's recipe), and it fails minutes later as an out-of-memory kill with no
    message, possibly taking the machine's other jobs with it; nobody means that, so it is an error before anything
    is built or written. `accelerator: cpu` set in a recipe or on the command line is a choice (a large-memory node,
    a crash to reproduce), so it trains, with a warning.

    Args:
        cfg: the composed config.
        model_cfg: the resolved model config (`enc_embed_dim` tells a ViT-L).
        found: what `accelerator="auto"` resolves to (default: `accelerator_found()`; tests pass it).

    Raises:
        ValueError: a ViT-L model with `trainer.accelerator=auto` resolving to the CPU.
    """
    if int(model_cfg.get("enc_embed_dim", 0)) < VIT_L_DIM:
        return
    asked = str(cfg.trainer.accelerator).lower()
    if asked not in ("auto", "cpu"):
        return
    if asked == "auto" and (found or accelerator_found()) != "cpu":
        return
    what = (
        f"model={cfg.model} (a ViT-L encoder) on the CPU will be extremely slow and memory-hungry (it can exhaust "
        "the machine's RAM); for a CPU run use EXP=debug (exp=debug, the tiny model)"
    )
    if asked == "cpu":
        log.warning("%s; training on the CPU as trainer.accelerator=cpu asks", what)
        return
    raise ValueError(
        f"trainer.accelerator=auto found no GPU, and {what}; to train this model on the CPU anyway pass "
        "trainer.accelerator=cpu"
    )


PRECISIONS = ("32-true", "bf16-mixed", "16-mixed")
"""The `trainer.precision` values training supports. The other Lightning values ("64-true", "bf16-true", "16-true",
"transformer-engine", ...) convert the weights but not the batch, whose clips stay float32 (and the loss terms run in
fp32 by design), so they failed at step 0 with a dtype mismatch inside the first convolution."""
PRECISION_ALIASES = {"32": "32-true", "16": "16-mixed", "bf16": "bf16-mixed"}
"""Lightning's short names of the supported values (a YAML `precision: 32` reads as "32")."""


def check_trainer(t: TrainerConfig) -> None:
    """Raise ValueError naming the key when a `trainer:` value cannot bound the run or cannot train.

    Training is bounded by `max_steps` alone (epochs are unbounded), so Lightning's -1 = "no limit" would train
    forever and the cosine schedule would need a length of infinity.
    """
    if isinstance(t.max_steps, bool) or not isinstance(t.max_steps, int) or t.max_steps <= 0:
        raise ValueError(
            f"config key trainer.max_steps must be a positive number of optimiser steps (the run and the cosine "
            f"schedule end there), got {t.max_steps!r}"
        )
    if str(t.precision) not in PRECISIONS and str(t.precision) not in PRECISION_ALIASES:
        raise ValueError(
            f"config key trainer.precision: {t.precision!r} is not supported for training; expected one of "
            f"{', '.join(PRECISIONS)} (bf16-mixed on GPUs that have bf16; the '-true' low-precision and 64-bit "
            "modes do not convert the float32 clips and fail at the first step)"
        )
    _check_devices(t.devices, str(t.accelerator).lower())
    for key, least, why in (
        ("num_nodes", 1, "machines taking part in DDP"),
        ("accumulate_grad_batches", 1, "batches per optimiser step (0 divides by zero at the first step)"),
        ("log_every_n_steps", 1, "training batches between log lines"),
        (
            "val_check_interval",
            1,
            "training batches between validations (epochs are only a data-pipeline notion here, so no fraction of one)",
        ),
        ("checkpoint_every_n_steps", 1, "optimiser steps between checkpoints"),
        ("num_sanity_val_steps", -1, "validation batches before training (-1: all of them)"),
    ):
        value = getattr(t, key)
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"config key trainer.{key} must be an integer >= {least} ({why}), got {value!r}")
    clip = t.gradient_clip_val
    if isinstance(clip, bool) or not isinstance(clip, (int, float)) or not clip >= 0:
        # a negative clip norm makes torch's clip coefficient negative: every step would flip the gradients
        raise ValueError(f"config key trainer.gradient_clip_val must be a number >= 0 (0 = off), got {clip!r}")


def _devices_error(devices: Any, expected: str) -> ValueError:
    return ValueError(f"config key trainer.devices: {devices!r} is not a valid value; expected {expected}")


def _check_devices(devices: Any, accelerator: str) -> None:
    """Refuse a `trainer.devices` Lightning would refuse (with a MisconfigurationException or a TypeError naming
    only `Trainer(devices=...)`), naming the key and what is accepted for `accelerator`.

    What Lightning accepts: "auto"; a number of devices (a positive int, or -1 = every GPU); GPU ids as a list or a
    comma-separated string. On the CPU (trainer.accelerator=cpu, or auto on a machine without a GPU) a device is a
    process, so only a positive count means something there. Whether the GPUs asked for exist is left to Lightning,
    which names the missing ids.
    """
    given = devices
    if devices == "auto" or (type(devices) is int and devices >= 1):
        return
    if accelerator == "auto":  # only now: finding the accelerator asks torch about the GPUs
        accelerator = accelerator_found()
    if accelerator == "cpu":
        if not (isinstance(devices, str) and devices.strip().isdigit() and int(devices) >= 1):
            raise _devices_error(given, "on the CPU a positive number of processes, or auto")
        return
    expected = "auto, a positive number of devices, -1 (every GPU), or GPU ids such as [0, 1] or '0,1'"
    if isinstance(devices, str):
        text = devices.strip()
        try:
            ids = [int(x) for x in text.split(",") if x.strip()] if "," in text else None
            count = int(text) if ids is None else None
        except ValueError:
            raise _devices_error(given, expected) from None
        devices = ids if ids is not None else count
    if isinstance(devices, (list, tuple)):
        ok = bool(devices) and all(type(i) is int and i >= 0 for i in devices) and len(set(devices)) == len(devices)
    else:
        ok = type(devices) is int and (devices >= 1 or devices == -1)
    if not ok:
        raise _devices_error(given, expected)


def check_loss_weights(criterion) -> None:
    """Refuse a `Criterion` that enables no term: the run would train (and checkpoint) a network nothing
    supervises, with a loss of 0 at every step.

    Raises:
        ValueError: naming the weight keys and what a term needs.
    """
    from endo3r.losses.criterion import DEFAULT_WEIGHTS

    if not criterion.active_terms():
        keys = ", ".join(f"loss.weights.{t}={w}" for t, w in criterion.weights.items())
        raise ValueError(
            f"config keys {keys}: every loss term is off, so nothing would be trained; give at least one term a "
            f"positive weight (the defaults: {', '.join(f'{t}={w}' for t, w in DEFAULT_WEIGHTS.items())})"
        )


def check_resume_fits(resumed: CheckpointFile, module: Any, cfg: TrainConfig, model_cfg: dict) -> None:
    """Refuse a resume whose checkpoint's weights do not fit the network the current config builds.

    Lightning's restore would fail on it with a bare "Missing key(s) in state_dict" RuntimeError; a model config
    change that leaves the weights' names and shapes alone (e.g. `mem_dropout`) resumes, with save_config's diff
    warning.

    Args:
        resumed: the checkpoint the run resumes from, as `read_checkpoint` read it (memory-mapped: only its names
            and shapes are looked at here; Lightning's restore reads the weights).
        module: the freshly built LightningModule (its network is `module.net`).
        cfg: the composed config (its `model` / `model_overrides` are quoted).
        model_cfg: the model config this launch built.

    Raises:
        ValueError: naming the checkpoint, the model config keys that differ and the ways out.
    """
    saved = resumed.state_dict  # the LightningModule's `net.` prefix removed
    own = module.net.state_dict()
    missing = [k for k in own if k not in saved]
    unexpected = [k for k in saved if k not in own]
    reshaped = [k for k in own if k in saved and tuple(saved[k].shape) != tuple(own[k].shape)]
    if not (missing or unexpected or reshaped):
        return
    old_cfg = resumed.model_config
    if old_cfg is not None:
        diff = config_diff(_plain(old_cfg), _plain(model_cfg))
        what = f"model config {'; '.join(diff)} (checkpoint -> this launch)" if diff else "the same model config"
    else:
        what = "no recorded model config"
    counts = f"{len(missing)} missing, {len(unexpected)} unexpected, {len(reshaped)} of another shape"
    example = (missing or unexpected or reshaped)[:3]
    raise ValueError(
        f"cannot resume {resumed.path} with model={cfg.model} model_overrides={list(cfg.model_overrides)}: the run was "
        f"trained with another network ({what}); its weights do not fit ({counts}, e.g. {example}). A resume cannot "
        "change the model: drop the override (use the run's model= and model_overrides=) to resume it, or pass a new "
        "run_dir= to train this model from the start"
    )


def resumed_principal_point(resumed: CheckpointFile, cfg: TrainConfig, model_cfg: dict) -> dict:
    """`model_cfg` with the principal-point convention of the checkpoint a run resumes from (`resumed`, as
    `read_checkpoint` read it; its `principal_point`: "half_size" for one recorded before the setting existed).

    The weights were trained to be read with that convention, so the model YAML's value (its default may have
    changed since the run started) gives way to it, with a log line. An explicit
    `model_overrides=[principal_point=...]` that names another is a model change, which a resume refuses, as
    `check_resume_fits` refuses another structure: the run's earlier steps fitted their cameras the other way.

    Raises:
        ValueError: the checkpoint records a convention that is not a `PRINCIPAL_POINTS` name (naming the file); the
            override differs from the checkpoint's convention (naming both and the ways out).
    """
    from pipeline.config import parse_overrides

    kept = resumed.principal_point  # refuses a recorded name of no convention, naming the file
    # the raw parse only tells whether the key was given: its value may be an interpolation (${oc.env:PP}), which
    # load_model_config resolved into model_cfg
    given = parse_overrides(list(cfg.model_overrides), "config key model_overrides", resolve=False)
    if "principal_point" in given and model_cfg["principal_point"] != kept:
        raise ValueError(
            f"cannot resume {resumed.path} with model_overrides=[principal_point={model_cfg['principal_point']}]: the "
            f"run was trained with principal_point={kept}, and a resume cannot change the model; drop the override "
            "to resume it, or pass a new run_dir= to train with the other convention from the start"
        )
    if model_cfg["principal_point"] != kept:
        log.info(
            "resuming %s: principal_point=%s, as the run was trained (model=%s has %s)",
            resumed.path, kept, cfg.model, model_cfg["principal_point"],
        )  # fmt: skip
    return {**model_cfg, "principal_point": kept}


def _plain(d: Any) -> Any:
    """Lists for tuples, so a config read back from a checkpoint compares equal to the one built now."""
    if isinstance(d, dict):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_plain(v) for v in d]
    return d


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def config_diff(old: dict, new: dict) -> list[str]:
    """Lines `key: old -> new` for every leaf that differs between two nested config dicts."""
    a, b = _flatten(old), _flatten(new)
    missing = "<absent>"
    keys = sorted(set(a) | set(b))
    return [
        f"{k}: {a.get(k, missing)!r} -> {b.get(k, missing)!r}" for k in keys if a.get(k, missing) != b.get(k, missing)
    ]


def save_config(run_dir: Path, resolved: dict, resuming: bool) -> list[str]:
    """Write `run_dir/config.yaml`; when resuming, log (once, as a warning) how it differs from the previous one.

    Call it only once the launch is known to train (every check of `run` passed: data found, the resumed or
    init checkpoint fits the network): the file describes the run that happened. A previous config written before
    `ModelConfig.principal_point` existed is compared as recording `UNRECORDED_PRINCIPAL_POINT`
    (`fill_principal_point`), the convention that run trained with and its resume keeps (`resumed_principal_point`).

    Returns:
        The difference lines (empty for a fresh run or an identical config).
    """
    from pipeline import atomic_write

    path = run_dir / paths.RUN_CONFIG
    diff: list[str] = []
    if resuming and path.is_file():
        previous = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
        recorded = previous.get("model_config") if isinstance(previous, dict) else None
        if isinstance(recorded, dict):
            # one written before the field existed: the key's absence is no change of the model
            previous["model_config"] = fill_principal_point(recorded)
        diff = config_diff(previous, resolved)
        if diff:
            log.warning("resuming %s with a config that differs from %s:\n  %s", run_dir, path, "\n  ".join(diff))
    run_dir.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        Path(tmp).write_text(OmegaConf.to_yaml(OmegaConf.create(resolved)))
    return diff


def _loggers(run_dir: Path) -> list:
    from lightning.pytorch.loggers import CSVLogger

    loggers = [CSVLogger(save_dir=str(run_dir), name="logs")]
    try:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers.append(TensorBoardLogger(save_dir=str(run_dir), name="tensorboard"))
    except ModuleNotFoundError:  # tensorboard not installed: CSV only
        pass
    return loggers


def checkpoint_step(path: Path) -> int:
    """The optimiser step a Lightning checkpoint was saved at (its `global_step`, from `read_checkpoint`).

    Raises:
        ValueError: the file cannot be read as a checkpoint or has no integer `global_step`.
    """
    try:
        # memory-mapped: the weights and optimiser state (GBs for ViT-L) are not read, only the pickled structure
        step = read_checkpoint(path).global_step
    except FileNotFoundError as e:  # a save_last="link" last.ckpt whose target was removed
        raise ValueError(f"{path}: cannot read it as a Lightning checkpoint (no file behind the name)") from e
    except ValueError as e:
        raise ValueError(f"{path}: cannot read it as a Lightning checkpoint ({e})") from e
    if step is None:
        raise ValueError(f"{path}: expected a Lightning checkpoint with an integer 'global_step', it records none")
    return step


VIT_L_DIM = 1024
"""Encoder width of ViT-L (DUSt3R / Spann3R): a model this large is not meant to train from random weights."""
HPC_PATTERN = "hpc_ckpt_*.ckpt"
"""Lightning's SLURM checkpoints: written to the run folder on the requeue signal (SIGUSR1), numbered upwards."""


def _resume_rank(path: Path) -> int:
    """Tie-break among checkpoints of one step: last*.ckpt (saved at a batch end) over the periodic / on-exception
    files, over an hpc checkpoint (saved from a signal handler, at whatever point the step had reached)."""
    if path.name.startswith("last"):
        return 2
    return 0 if path.name.startswith("hpc_ckpt_") else 1


def _resume_candidates(run_dir: Path, announce: bool) -> tuple[list[tuple[int, int, int, Path]], list[str]]:
    """The readable checkpoints of a run folder as (step, `_resume_rank`, mtime, path), best first, and the
    unreadable ones (skipped, each with a warning where `announce`)."""
    files = sorted((run_dir / paths.RUN_CHECKPOINTS).glob("*.ckpt")) + sorted(run_dir.glob(HPC_PATTERN))
    found: list[tuple[int, int, int, Path]] = []
    broken: list[str] = []
    for path in files:
        try:
            step = checkpoint_step(path)
        except ValueError as e:
            broken.append(str(path))
            if not announce:
                continue
            if path.match(HPC_PATTERN):
                # RunCheckpoint renames its files into place, but Lightning writes this one in place from the
                # requeue signal's handler: a kill (the job's time limit) during that write cuts it short. The
                # innermost error only: the ones around it name the file again and advise a re-download.
                cause = e
                while cause.__cause__ is not None:
                    cause = cause.__cause__
                log.warning(
                    "skipping SLURM checkpoint %s (%d bytes): it cannot be read (%s: %s), most likely cut short by a "
                    "kill while Lightning wrote it on the requeue signal; it cannot be resumed: delete it",
                    path, path.stat().st_size, type(cause).__name__, cause,
                )  # fmt: skip
            else:
                log.warning("skipping checkpoint %s: %s", path, e)
            continue
        found.append((step, _resume_rank(path), path.stat().st_mtime_ns, path))
    return sorted(found, reverse=True), broken


def resume_checkpoint(run_dir: Path | str, announce: bool = True) -> tuple[Path, int] | None:
    """The checkpoint a rerun resumes from: the one with the highest `global_step` in the run folder.

    Candidates are `run_dir/checkpoints/*.ckpt` (last.ckpt, the periodic and on-exception `epoch=E-step=S.ckpt`)
    and Lightning's SLURM `run_dir/hpc_ckpt_*.ckpt`. Lightning's own `ckpt_path="last"` ignores the hpc files, so
    a job killed after its requeue checkpoint would silently resume from an older last.ckpt. Ties go to last.ckpt.
    An unreadable candidate (a truncated file, e.g. an hpc checkpoint whose in-place write a kill cut short) is
    skipped with a warning, and the choice's line names it.

    Args:
        run_dir: the run folder.
        announce: log the choice and the files skipped, on global rank 0 only (`run` does; the command line's
            look ahead with `finished_step` does not, so a launch says it once).

    Returns:
        (path, global_step), or None when the folder holds no checkpoint (a fresh run).

    Raises:
        ValueError: there are checkpoints but none can be read (starting over would silently drop the run).
    """
    from lightning.pytorch.utilities import rank_zero_only

    run_dir = Path(run_dir)
    # every DDP rank picks the checkpoint itself; global rank 0 alone says which and what it skipped
    announce = announce and rank_zero_only.rank == 0
    found, broken = _resume_candidates(run_dir, announce)
    if not found:
        if broken:
            raise ValueError(
                f"{run_dir}: no readable checkpoint to resume from ({', '.join(broken)} cannot be read); "
                "move them away to start the run over"
            )
        return None
    step, _, _, best = found[0]
    others = ", ".join(f"{p.name} (step {s})" for s, _, _, p in found[1:])
    skipped = f"; skipped the unreadable {', '.join(Path(b).name for b in broken)}" if broken else ""
    if announce:
        log.info(
            "resume checkpoint: %s at step %d%s%s", best, step, f"; also found {others}" if others else "", skipped
        )
    return best, step


def _nonfinite_in_file(path: Path) -> list[str]:
    """`checkpoint_nonfinite` of a checkpoint file (memory-mapped where torch can: every tensor is read once, none
    kept).

    Read with the loader `checkpoint_step` reads through (`read_checkpoint`'s: the `argparse.Namespace` of older
    files allowed, a legacy non-zip file read whole), so a file `resume_checkpoint` picks is never refused here as
    unreadable; `read_checkpoint` itself keeps only the weights, and the optimiser state is checked too.
    """
    from endo3r.model.checkpoint import load_torch_file
    from endo3r.training.callbacks import checkpoint_nonfinite

    ckpt = load_torch_file(Path(path), trust=False)
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path}: expected a Lightning checkpoint (a dict), got {type(ckpt).__name__}")
    return checkpoint_nonfinite(ckpt)


def check_resume_finite(run_dir: Path | str, resume_from: Path, step: int) -> None:
    """Refuse to resume a checkpoint whose weights or optimiser state hold NaN or inf (see `resume_refusal`).

    Raises:
        ValueError: `resume_refusal`'s message.
    """
    refusal = resume_refusal(run_dir, resume_from, step)
    if refusal is not None:
        raise ValueError(refusal[0])


def resume_refusal(run_dir: Path | str, resume_from: Path, step: int) -> tuple[str, bool] | None:
    """Why a checkpoint whose weights or optimiser state hold NaN or inf cannot be resumed, or None when it can.

    Lightning restores such a file without a word: NaN moments turn the weights NaN at the first step (every rerun
    then fails the same way), an inf second moment freezes its weights. The file is left where it is: it may be
    the only record of the run's finite weights, and which way out fits (an earlier checkpoint, or these weights
    with fresh moments) is the user's call, so the message gives both. Files `RunCheckpoint` wrote are checked at
    their save; this is for older ones and for Lightning's SLURM `hpc_ckpt_*.ckpt`, written without that check.
    Only the chosen file is read in full (the cost of a second read of it); the others only when it is refused, to
    name the one a rerun would take once the bad ones are moved.

    Returns:
        None, or (message, whether the weights are among the bad tensors): the message names the file, the first
        bad tensors, which files to move away and what a rerun then resumes from (or that none is left), and how
        to keep the weights where they are finite.

    Raises:
        ValueError: a file cannot be read.
    """
    bad = _nonfinite_in_file(resume_from)
    if not bad:
        return None
    run_dir = Path(run_dir)
    found, _ = _resume_candidates(run_dir, announce=False)
    poisoned, fallback = [resume_from], None
    for s, _, _, path in found:
        if path == resume_from:
            continue
        if _nonfinite_in_file(path):
            poisoned.append(path)
        else:
            fallback = (path, s)
            break
    in_weights = weights_among(bad)
    then = (
        f"a rerun then resumes from {fallback[0]} (step {fallback[1]})"
        if fallback
        else "no other checkpoint there is free of NaN / inf, so a rerun then starts the run over"
    )
    keep = ""
    if not in_weights:
        from endo3r.cli import display_path, next_command

        export = next_command("checkpoint", display_path(resume_from), "weights.pth")
        keep = (
            f" To keep these weights with fresh AdamW moments instead, export them (`{export}`) and train a new "
            "run_dir= with init_ckpt=weights.pth."
        )
    message = (
        f"{nonfinite_resume_message(resume_from, step, bad)} Move (or delete) {', '.join(str(p) for p in poisoned)} "
        f"out of {run_dir}; {then}.{keep}"
    )
    return message, in_weights


def finished_step(cfg: TrainConfig) -> int | None:
    """The step `cfg.run_dir`'s newest checkpoint (see `resume_checkpoint`) reached, when it is at `max_steps`.

    A finished run's checkpoint is what eval, reconstruct and export take, so it is checked as a resume would be
    (`resume_refusal`, one read of the file): NaN / inf weights are an error, since the run has nothing usable to
    show; finite weights beside a NaN / inf optimiser state are the run's result all the same, with a warning
    that raising max_steps cannot resume them.

    Returns:
        That step, or None when there is something to train (no checkpoint, or one below max_steps).

    Raises:
        ValueError: checkpoints exist but none is readable (see `resume_checkpoint`), or the newest holds NaN / inf
            weights (naming the files to move away; a rerun then trains from the newest clean checkpoint).
    """
    chosen = resume_checkpoint(cfg.run_dir, announce=False)
    if chosen is None or chosen[1] < cfg.trainer.max_steps:
        return None
    refusal = resume_refusal(cfg.run_dir, *chosen)
    if refusal is not None:
        message, in_weights = refusal
        if in_weights:
            raise ValueError(
                f"{cfg.run_dir}: the run reached step {chosen[1]} >= max_steps {cfg.trainer.max_steps}, but its "
                f"checkpoint is not usable (eval, reconstruct or export of it would give NaN): {message}"
            )
        log.warning("the run's weights are finite (eval, reconstruct and export can use them), but %s", message)
    return chosen[1]


def _shows_bar(t: TrainerConfig) -> bool:
    """Whether the run draws a progress bar: asked for and stdout is a terminal (Lightning's bars write there: its
    tqdm bar to sys.stdout, its rich bar through a console on stdout). In a log (a SLURM job's, a pipe) the tqdm bar
    writes a carriage-return redraw per step, as the prepare's bars did before `pipeline.progress`; `ProgressLog`
    writes the progress there as lines instead."""
    from pipeline.progress import stream_is_tty

    return t.enable_progress_bar and stream_is_tty(sys.stdout)


def _progress_bar(t: TrainerConfig) -> list:
    """The progress bar callback: Lightning's rich bar, described by step (its "Epoch 1/-2" says nothing here).

    Training is bounded by `max_steps` with unbounded epochs (`max_epochs=-1`), so the default description
    "Epoch e/max_epochs-1" shows a negative bound. Empty without rich (the tqdm bar prints "Epoch e" only) or
    with the bar off.
    """
    if not _shows_bar(t):
        return []
    from importlib.util import find_spec

    if find_spec("rich") is None:  # Lightning then uses its tqdm bar
        return []
    from lightning.pytorch.callbacks import RichProgressBar

    class StepBoundBar(RichProgressBar):
        """Rich bar whose training description is `Epoch e (max_steps M)`."""

        def _get_train_description(self, current_epoch: int) -> str:
            text = f"Epoch {current_epoch} (max_steps {self.trainer.max_steps})"
            # as Lightning does: pad to the validation description so the two bars do not flicker
            return f"{text:{len(self.validation_description)}}"

    return [StepBoundBar()]


def _record_launch(run_dir: Path, resuming: bool) -> None:
    """One line per launch in run_dir/provenance.jsonl (global rank 0 only): a run resumed by another revision
    or software stack says so."""
    from lightning.pytorch.utilities import rank_zero_only

    from endo3r.provenance import append_provenance

    if rank_zero_only.rank == 0:
        append_provenance(run_dir / "provenance.jsonl", launch="resume" if resuming else "start")


class _NoTips(logging.Filter):
    """Drops Lightning's "💡 Tip: ... try installing litlogger / litmodels" lines: advertisements for a cloud
    service printed on every launch, not something about this run."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("💡 Tip")


def _quiet_lightning_tips() -> None:
    """Install `_NoTips` on the loggers Lightning's rank-zero messages go through (once per process)."""
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        target = logging.getLogger(name)
        if not any(isinstance(f, _NoTips) for f in target.filters):
            target.addFilter(_NoTips())


def check_clip_size(sources: list, model_cfg: dict, model: str) -> None:
    """Refuse clips of another size than the model's `img_size`: the network would train at one resolution and
    `reconstruct` / `eval`, which resize every input to `img_size`, would run it at another.

    Raises:
        ValueError: naming the dataset, both sizes and the two ways to make them agree.
    """
    want = tuple(int(v) for v in model_cfg["img_size"])
    for s in sources:
        if s.size_hw is not None and tuple(s.size_hw) != want:
            (h, w), (mh, mw) = s.size_hw, want
            raise ValueError(
                f"dataset {s.name}: its clips are {w}x{h} (stages.rectify.params.width/height), but model={model} "
                f"has img_size [{mh}, {mw}], the size reconstruct and eval run it at; prepare the clips at {mw}x{mh} "
                f"(data.prepare_overrides=[stages.rectify.params.width={mw},stages.rectify.params.height={mh},...], "
                f"the same overrides as make prepare-data) or train another model (model=, model_overrides=)"
            )


def run(cfg: TrainConfig, criterion: Callable | None = None, callbacks: list | None = None):
    """Train (or resume) according to `cfg`.

    Args:
        cfg: the composed config.
        criterion: optional stand-in for `endo3r.losses.Criterion` (tests).
        callbacks: extra Lightning callbacks (e.g. bench/train_step.py's step timer), after the run's own.

    Returns:
        The finished `lightning.Trainer` (for a run already at `max_steps`, Lightning restores it and trains
        nothing; the command line stops before that, see `finished_step`).
    """
    import lightning as L

    from endo3r.model.config import load_model_config
    from endo3r.training.data import Endo3RDataModule, check_trainable
    from endo3r.training.module import Endo3RLitModule

    check_trainer(cfg.trainer)
    _quiet_lightning_tips()
    model_cfg = load_model_config(cfg.model, list(cfg.model_overrides)).to_dict()
    run_dir = Path(cfg.run_dir)
    chosen = resume_checkpoint(run_dir)
    resume_from = chosen[0] if chosen is not None else None
    resuming = resume_from is not None

    _check_launch(cfg, model_cfg, resuming, criterion is None)
    if chosen is not None:  # before the data setup and any write to the run folder
        check_resume_finite(run_dir, *chosen)
        resumed = read_checkpoint(resume_from)  # once, for the convention here and the fit of its weights below
        model_cfg = resumed_principal_point(resumed, cfg, model_cfg)
    resolved = {**dataclasses.asdict(cfg), "model_config": model_cfg}
    L.seed_everything(cfg.seed, workers=True)
    configs_dir = paths.resolve_configs_dir(cfg.configs_dir)
    dm = Endo3RDataModule(cfg.mix, cfg.cache_root, cfg.data, configs_dir)
    dm.setup("fit")  # fail fast (missing shards) before building the model
    check_clip_size(dm.sources, model_cfg, cfg.model)
    if criterion is None:  # a stand-in criterion decides itself which samples it trains on
        check_trainable(dm.sources, enabled_terms(cfg), configs_dir / "mixes" / f"{cfg.mix}.yaml")
    module = Endo3RLitModule(
        model_cfg=model_cfg,
        loss_cfg=dataclasses.asdict(cfg.loss),
        optim_cfg=dataclasses.asdict(cfg.optim),
        init_ckpt=cfg.init_ckpt,
        criterion=criterion,
        val_names=dm.val_names,
    )
    if resuming:
        check_resume_fits(resumed, module, cfg, model_cfg)
    else:
        module.load_init()  # here rather than at fit start: a file of another model size is refused before any write
    trainer, ckpt = _trainer(cfg, run_dir, bool(dm.val_names), callbacks)
    # only now: a launch refused by any check above must not create or replace the config of the run folder
    save_config(run_dir, resolved, resuming)
    # "from scratch" would read wrong beside the init_ckpt line: a new run may start from a checkpoint's weights
    log.info("resuming from %s" if resuming else "starting a new run in %s", resume_from if resuming else run_dir)
    _record_launch(run_dir, resuming)
    _fit(trainer, module, dm, resume_from, ckpt)
    if trainer.is_global_zero:
        _print_run(trainer, run_dir, ckpt)
    return trainer


def _check_launch(cfg: TrainConfig, model_cfg: dict, resuming: bool, check_criterion: bool) -> None:
    """The checks that need neither the data nor the network: the loss config (`check_criterion`: no stand-in
    criterion), a ViT-L from random weights (a warning), the init checkpoint's file, the accelerator; each fails with
    its config key before the data setup, which may send the user to prepare data for a run that cannot start."""
    if check_criterion:  # a bad loss.weights / loss.options key fails here, not after the data setup
        check_loss_weights(_criterion(cfg))
    if not cfg.init_ckpt and not resuming and int(model_cfg.get("enc_embed_dim", 0)) >= VIT_L_DIM:
        log.warning(
            "model=%s (a ViT-L encoder) trains from random weights because init_ckpt is null; start from "
            "pretrained weights (the paper's ablation baseline is MonST3R): pass init_ckpt=<MonST3R_PO-TA-S-W_"
            "ViTLarge_BaseDecoder_512_dpt.pth, spann3r.pth or DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth>",
            cfg.model,
        )
    if cfg.init_ckpt and not resuming and not Path(cfg.init_ckpt).expanduser().is_file():
        # read only after the data setup and the model build: say it before either
        from endo3r.model.checkpoint import SOURCES

        # null only where the recipe trains from scratch: a GT-free recipe (finetune_videos) learns nothing from it
        null = "" if float(cfg.loss.weights.get("conf", 0.0)) <= 0 else ", or init_ckpt=null for random weights"
        raise FileNotFoundError(
            f"config key init_ckpt: checkpoint file {cfg.init_ckpt} not found (a DUSt3R / MonST3R / Spann3R / "
            f"Endo3R file; pass init_ckpt=<file>{null}). Public weights: {SOURCES}"
        )
    # before the data check: a run that cannot start here must not first send the user to prepare its data
    check_model_fits_accelerator(cfg, model_cfg)


def _criterion(cfg: TrainConfig):
    """The `Criterion` the config's `loss:` section builds, for the checks of its terms (which terms a convention
    of principal point does not change: the LightningModule builds the one that trains, `build_criterion`)."""
    from endo3r.geometry.camera import PIXEL_CENTRE

    return build_criterion(cfg.loss, PIXEL_CENTRE)


def enabled_terms(cfg: TrainConfig) -> dict[str, float]:
    """The loss terms the config enables (a positive weight; a key left out takes its default), with their weights."""
    criterion = _criterion(cfg)
    return {t: float(criterion.weights[t]) for t in criterion.active_terms()}


def run_checkpoint(run_dir: Path, every_n_train_steps: int) -> RunCheckpoint:
    """The run's checkpoint callback: run_dir/checkpoints, last.ckpt, a file every `every_n_train_steps` steps and
    one on an exception."""
    return RunCheckpoint(
        dirpath=str(run_dir / paths.RUN_CHECKPOINTS),
        save_last=True,
        every_n_train_steps=every_n_train_steps,
        save_on_exception=True,
        # A run folder moved or copied elsewhere restores no last_model_path (the dirpath differs), so with the
        # counter Lightning would write last-v1.ckpt beside the stale last.ckpt; one name per step is all we need
        enable_version_counter=False,
    )


def _trainer(cfg: TrainConfig, run_dir: Path, validate: bool, callbacks: list | None):
    """The Lightning Trainer of the run and its checkpoint callback (`RunCheckpoint` under run_dir/checkpoints)."""
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor

    from endo3r.training.callbacks import EpochSeed, ProgressLog

    t = cfg.trainer
    ckpt = run_checkpoint(run_dir, t.checkpoint_every_n_steps)
    trainer = L.Trainer(
        default_root_dir=str(run_dir),
        max_steps=t.max_steps,
        max_epochs=-1,
        precision=t.precision,
        accelerator=t.accelerator,
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy=t.strategy,
        accumulate_grad_batches=t.accumulate_grad_batches,
        gradient_clip_val=t.gradient_clip_val or None,
        log_every_n_steps=t.log_every_n_steps,
        val_check_interval=t.val_check_interval if validate else None,
        check_val_every_n_epoch=None,
        limit_val_batches=None if validate else 0,
        num_sanity_val_steps=t.num_sanity_val_steps,
        enable_progress_bar=_shows_bar(t),
        logger=_loggers(run_dir),
        callbacks=[
            ckpt,
            EpochSeed(),
            ProgressLog(t.log_every_n_steps),
            LearningRateMonitor(logging_interval="step"),
            *_progress_bar(t),
            *(callbacks or []),
        ],
    )
    return trainer, ckpt


def _fit(trainer, module, dm, resume_from: Path | None, ckpt) -> None:
    """`trainer.fit`, resuming from `resume_from` where given; SIGTERM and Ctrl-C are logged with the step and the
    checkpoint a rerun resumes from, then re-raised (Ctrl-C as `SystemExit(INTERRUPTED_STATUS)`)."""
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    resuming = resume_from is not None
    try:
        with warnings.catch_warnings():
            if resuming:  # the checkpoints being resumed are in it: Lightning's warning about that is noise here
                warnings.filterwarnings("ignore", message=r"Checkpoint directory .* exists and is not empty")
            # Lightning's own use of a torch API torch 2.14 deprecates, once per batch fetch: not the user's to fix
            warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")
            # an explicit path: Lightning's "last" would not see the SLURM hpc checkpoints (see resume_checkpoint)
            trainer.fit(module, datamodule=dm, ckpt_path=str(resume_from) if resuming else None)
    except SIGTERMException:
        # the loops raise it at the end of the batch SIGTERM arrived in; ModelCheckpoint(save_on_exception) has
        # saved that step by now
        if trainer.is_global_zero:
            log.warning(
                "stopped by SIGTERM at step %d (checkpoint %s); rerun the same command to resume",
                trainer.global_step,
                ckpt.last_model_path or "none",
            )
        raise
    except SystemExit as e:
        # Lightning answers Ctrl-C by saving (ModelCheckpoint's save_on_exception) and exiting with status 1
        if not trainer.interrupted:
            raise
        if trainer.is_global_zero:
            log.warning(
                "interrupted at step %d (checkpoint %s); rerun the same command to resume",
                trainer.global_step,
                ckpt.last_model_path or "none",
            )
        # 1 reads as a failure to a shell or job chain; 130 is Ctrl-C's status, as prepare and eval exit with
        raise SystemExit(INTERRUPTED_STATUS) from e


def _print_run(trainer, run_dir: Path, ckpt) -> None:
    """Where the run's config, checkpoints and logs went, and the commands to go on with."""
    print(f"run folder: {run_dir}")
    print(f"  config: {run_dir / paths.RUN_CONFIG} (code and software of every launch: provenance.jsonl)")
    print(f"  checkpoints: {run_dir / paths.RUN_CHECKPOINTS} (last: {ckpt.last_model_path or 'none'})")
    print(f"  logs: {trainer.loggers[0].log_dir if trainer.loggers else 'none'}")
    print(f"  global step: {trainer.global_step}")
    if ckpt.last_model_path:
        from endo3r.cli import display_path, next_command

        last_ckpt = display_path(ckpt.last_model_path)
        print(
            f"next: {next_command('eval', f'ckpt={last_ckpt}', 'dataset=<id>')}, "
            f"{next_command('reconstruct', 'input=<video>', f'ckpt={last_ckpt}')}, "
            f"or {next_command('checkpoint', last_ckpt, '<file>.pth')} (the released {{'model': ...}} layout)"
        )


def main(argv: list[str] | None = None, prog: str = "endo3r.training.train") -> int:
    """Command-line entry point; returns the exit status (0 done, 2 a bad config or input, 130 / 143 stopped by
    Ctrl-C / SIGTERM after saving the step reached). `prog` is the name its lines show (`endo3r train` under the
    `endo3r` dispatcher)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv):
        from endo3r.cli import print_help
        from endo3r.options import options_help

        rest = [a for a in argv if a not in ("-h", "--help")]
        try:  # the values this command line would train with: default.yaml, then <exp>.yaml, then key=value
            values = dataclasses.asdict(compose(rest))
        except Exception:  # noqa: BLE001 - a bad override must not hide the help; show the schema's defaults
            values = None
        values_note = "  (values: configs/train/default.yaml, then configs/train/<exp>.yaml, then key=value)"
        print_help(options_help(TrainConfig, prog, values) + "\n" + values_note)
        return 0
    try:
        cfg = compose(argv)
        reached = finished_step(cfg)
        if reached is not None:
            # Lightning would restore the run, find its loop finished and still rewrite the run folder's files
            steps = f"step {reached} >= max_steps {cfg.trainer.max_steps}"
            print(f"{cfg.run_dir}: the run is already at {steps}; nothing to do (raise trainer.max_steps to go on)")
            return 0
        run(cfg)
    except SystemExit as e:
        from lightning.pytorch.utilities.exceptions import SIGTERMException

        if isinstance(e, SIGTERMException):
            # Lightning's exit code would be 0: a job chain must not take a preempted run for a finished one
            return 128 + signal.SIGTERM
        if e.code == INTERRUPTED_STATUS:  # `_fit` has logged the step saved and how to resume
            return INTERRUPTED_STATUS
        raise
    except KeyboardInterrupt:  # before training started (data or model setup): nothing was saved
        print(
            "interrupted before training started (nothing was saved); rerun the same command to go on", file=sys.stderr
        )
        return INTERRUPTED_STATUS
    except (ValueError, FileNotFoundError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        from lightning.fabric.utilities.exceptions import MisconfigurationException

        if not isinstance(e, MisconfigurationException):
            raise
        # a setting check_trainer does not know (Lightning's messages name the Trainer argument, i.e. trainer.<key>)
        print(f"{prog}: error: Lightning refused the trainer settings (trainer.* keys): {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
