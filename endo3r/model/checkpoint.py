"""One loader for DUSt3R, MonST3R, Spann3R and Endo3R checkpoint files (and plain / safetensors state dicts)."""

from __future__ import annotations

import argparse
import errno
import logging
import pickle
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torch import nn

from endo3r.geometry.camera import UNRECORDED_PRINCIPAL_POINT, check_principal_point

logger = logging.getLogger(__name__)

SOURCES = (
    "DUSt3R: DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth from the naver/dust3r README (download links); "
    "MonST3R: MonST3R_PO-TA-S-W_ViTLarge_BaseDecoder_512_dpt.pth from the Junyi42/monst3r README; "
    "Spann3R: spann3r.pth from the HengyiWang/spann3r README; "
    "Endo3R: endo3r.pth from the wrld/Endo3R README (Google Drive id 11hbBHEqBWes4oK2e8OeNi2RM-QtzhKE0)"
)
BACKBONE_PREFIX = "dust3r."
MODEL_CONFIG_KEY = "model_config"
"""Key of the `ModelConfig` dict an exported `{'model': state_dict}` file keeps beside its weights."""
METRIC_KEY = "metric"
"""Key of the bool an exported file keeps beside its weights: True when training supervised the metric scale."""


@dataclass
class CheckpointFile:
    """What the consumers of a checkpoint file use, from one read of it (`read_checkpoint`)."""

    path: str
    """The file read."""
    state_dict: dict[str, torch.Tensor]
    """The network's weights, flat (memory-mapped from the file where torch could map it)."""
    args: str | None = None
    """The constructor string of a DUSt3R-style file (`ckpt['args'].model`), for information only."""
    model_config: dict | None = None
    """The `ModelConfig` dict the file records, None for files that carry none."""
    metric: bool | None = None
    """Whether the network predicts millimetres (`metric_from_checkpoint`); None when the file records nothing."""
    global_step: int | None = None
    """The training step the file was saved at (a Lightning `.ckpt`'s `global_step`); None when it records none."""
    epoch: int | None = None
    """The training epoch the file was saved in (its `epoch`); None when it records none."""

    @property
    def principal_point(self) -> str:
        """The principal-point convention the weights were trained with (`ModelConfig.principal_point`): the one
        their recorded config names; "half_size" (W/2, H/2) for a file that records no config (the public
        checkpoints, trained so) and for a config recorded before the setting existed (`_recorded_config`).

        Raises:
            ValueError: the recorded config names no known convention (naming the file).
        """
        if self.model_config is None:
            return UNRECORDED_PRINCIPAL_POINT
        return check_principal_point(
            self.model_config["principal_point"], f"{self.path}: its model config records principal_point"
        )


@dataclass
class LoadReport:
    """What `load_checkpoint` did."""

    path: str
    """The file read."""
    layout: str
    """'dust3r' (backbone-only keys), 'spann3r' (dust3r.-prefixed + memory modules) or 'other'."""
    loaded: list[str] = field(default_factory=list)
    """Model keys set from the file, under the model's names (a DUSt3R file's `patch_embed.*` loads as an Endo3R's
    `dust3r.patch_embed.*`)."""
    missing: list[str] = field(default_factory=list)
    """Model keys the file does not provide (left as they were)."""
    unexpected: list[str] = field(default_factory=list)
    """File keys, as the file names them, with no counterpart in the model (ignored), in the file's order."""
    mismatched: list[tuple[str, tuple, tuple]] = field(default_factory=list)
    """(model key, file shape, model shape) of keys present in both with different shapes (not loaded)."""
    initialised: dict[str, str] = field(default_factory=dict)
    """Model key -> file key (the file's name) it was copied from, for copies that loaded (pos_patch_embed <-
    patch_embed, dec_blocks2 <- dec_blocks)."""
    args: str | None = None
    """The constructor string of a DUSt3R-style file (`ckpt['args'].model`), for information only."""
    global_step: int | None = None
    """The file's `CheckpointFile.global_step`."""
    epoch: int | None = None
    """The file's `CheckpointFile.epoch`."""

    def summary(self) -> str:
        return (
            f"{self.path} ({self.layout}): loaded {len(self.loaded)}, missing {len(self.missing)}, "
            f"unexpected {len(self.unexpected)}, shape-mismatched {len(self.mismatched)}, "
            f"initialised {len(self.initialised)}"
        )


def load_torch_file(path: Path, trust: bool):
    """The whole object a checkpoint file holds (`read_checkpoint` keeps only what a network needs; the resume check
    also reads the optimiser state), read as every project reader reads it: memory-mapped, weights-only unless
    `trust`, DUSt3R's argparse.Namespace allowed."""
    # Memory-mapped: the tensors stay in the file's pages until copied into a model, so the full 2 GB checkpoint
    # is never duplicated in RAM, and the second and third look at one file (config, shapes, weights) cost only
    # the unpickling. Files from before torch's zip format cannot be mapped and are read whole.
    _check_torch_file(path)
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            return _load_mapped(path, weights_only=True)
    except pickle.UnpicklingError as err:
        if not trust:
            # torch's text runs over several paragraphs; its last "WeightsUnpickler error:" line names the object
            detail = str(err).rsplit("WeightsUnpickler error:", 1)[-1].strip().splitlines()
            raise ValueError(
                f"{path}: holds objects outside the weights-only allow-list ({detail[0] if detail else err}); pass "
                "trust=True (reconstruct / eval / demo: ckpt_trust=true; endo3r checkpoint: --trust; for a training "
                "init_ckpt, convert it first with `endo3r checkpoint --trust in.pth out.pth`) only if you trust the "
                "file's origin"
            ) from err
        logger.warning("%s: loading with weights_only=False (trust=True)", path)
        try:
            return _load_mapped(path, weights_only=False)
        except (pickle.UnpicklingError, AttributeError, ImportError, KeyError) as full:
            # a class the file names that this environment lacks, or a pickle torch did not write
            raise ValueError(f"{path}: cannot be unpickled ({type(full).__name__}: {full})") from full


def is_safetensors(path: Path) -> bool:
    """Whether `path` is a safetensors file: by its suffix (any case) or its header, an 8-byte little-endian length
    followed by a JSON object (so a renamed file is still read as what it is)."""
    if Path(path).suffix.lower() == ".safetensors":
        return True
    with open(path, "rb") as f:
        head = f.read(9)
    return len(head) == 9 and head[8:9] == b"{" and 0 < int.from_bytes(head[:8], "little") < Path(path).stat().st_size


TORCH_FILE_MAGIC = (b"PK\x03\x04", b"\x80")
"""First bytes of what torch.save writes: a zip archive (torch >= 1.6) or a bare pickle (the legacy format)."""


def _check_torch_file(path: Path) -> None:
    # a text, JSON or image file would otherwise fail deep in the unpickler with "Unsupported operand 123"
    with open(path, "rb") as f:
        head = f.read(16)
    if not head:
        raise ValueError(
            f"{path}: not a readable checkpoint (the file is empty, 0 bytes); expected a file written by torch.save: "
            "re-download or re-export it"
        )
    if not head.startswith(TORCH_FILE_MAGIC):
        raise ValueError(
            f"{path}: not a readable checkpoint (it starts with {head[:8]!r}: neither a torch.save zip archive or "
            "pickle nor a safetensors file); expected a DUSt3R / MonST3R / Spann3R / Endo3R .pth, a training .ckpt "
            "or a .safetensors state dict"
        )


def _load_mapped(path: Path, weights_only: bool):
    try:
        try:
            return torch.load(path, map_location="cpu", weights_only=weights_only, mmap=True)
        except RuntimeError as err:
            if "mmap" not in str(err) and "zipfile" not in str(err):
                raise
            return torch.load(path, map_location="cpu", weights_only=weights_only)
    # empty, truncated or not a torch file at all (IndexError: a legacy pickle cut after its first byte; OSError
    # EINVAL: torch's zip reader on a zip cut past its first 4 KiB, so nearly any cut-short checkpoint)
    except OSError as err:
        # denied access, a failing disk, no memory for the map: the file may be fine, so the error says what
        # happened to the read instead of blaming the file's content
        if err.errno not in (errno.EINVAL, None):
            raise type(err)(err.errno, f"{path}: cannot read the checkpoint file ({err.strerror})") from err
        raise _unreadable(path, err) from err
    except (EOFError, RuntimeError, KeyError, IndexError) as err:
        raise _unreadable(path, err) from err


def _unreadable(path: Path, err: Exception) -> ValueError:
    return ValueError(
        f"{path}: not a readable checkpoint ({type(err).__name__}: {err}); expected a file written by torch.save "
        "(a DUSt3R / MonST3R / Spann3R / Endo3R .pth, or a training .ckpt): re-download or re-export it"
    )


def metric_from_hparams(hparams: dict) -> bool | None:
    """Whether a `make train` run supervised the metric scale, from its checkpoint's `hyper_parameters`.

    `endo3r.losses.LossOptions.metric_scale` makes L_conf normalise metric-flagged samples by their GT factor, so
    the network learns their scale in mm; it has no effect when the L_conf weight is 0 (or null). Which samples of
    the mix are metric is not in the checkpoint, so this says what the loss was set to supervise.

    Returns:
        True / False, or None when `hparams` holds no loss config.
    """
    loss = hparams.get("loss_cfg") if isinstance(hparams, dict) else None
    if not isinstance(loss, dict):
        return None
    from endo3r.losses.criterion import DEFAULT_WEIGHTS  # here: the loss package is not needed to load weights

    options = loss.get("options") or {}
    conf_weight = (loss.get("weights") or {}).get("conf", DEFAULT_WEIGHTS["conf"])  # as `Criterion` fills it
    return bool(options.get("metric_scale", False)) and bool(conf_weight)


def _recorded_config(ckpt: dict) -> dict | None:
    cfg = ckpt.get(MODEL_CONFIG_KEY)
    if not isinstance(cfg, dict):
        hp = ckpt.get("hyper_parameters")
        cfg = hp.get("model_cfg") if isinstance(hp, dict) else None
    return fill_principal_point(cfg) if isinstance(cfg, dict) else None


def fill_principal_point(model_config: dict) -> dict:
    """`model_config` (a recorded `ModelConfig` dict: a checkpoint's, a run's config.yaml) with
    `principal_point=UNRECORDED_PRINCIPAL_POINT` where it names none: recorded before the field existed, when every
    camera was estimated about (W/2, H/2). The field's default (a new training's convention) would misplace those
    weights' cameras by half a pixel, and a resume would read the key's absence as a model change. A new dict; a
    recorded convention is kept."""
    return {"principal_point": UNRECORDED_PRINCIPAL_POINT, **model_config}


def _recorded_metric(ckpt: dict) -> bool | None:
    if isinstance(ckpt.get(METRIC_KEY), bool):
        return ckpt[METRIC_KEY]
    return metric_from_hparams(ckpt.get("hyper_parameters"))


def _recorded_count(ckpt: dict, key: str) -> int | None:
    value = ckpt.get(key)
    # bool is an int subclass: a flag stored under the name is no step count
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def read_checkpoint(path: str | Path, trust: bool = False) -> CheckpointFile:
    """Read a checkpoint file once: its weights and what it records about them.

    Accepts `{'model': sd, ...}` (DUSt3R/MonST3R/Spann3R/Endo3R, Lightning-free training files), `{'state_dict': sd}`
    (Lightning: the LightningModule's attribute prefix such as 'net.' is removed), a plain state dict, and
    `.safetensors`. The model config is `model_config` beside `model` (a file written by `python -m
    endo3r.export.checkpoint`) or `hyper_parameters.model_cfg` (a `make train` last.ckpt); the metric flag is an
    exported file's `metric` record or a last.ckpt's loss config (`metric_from_hparams`); the training step and
    epoch are the top-level integer `global_step` and `epoch` (a Lightning checkpoint's).

    Args:
        path: the file.
        trust: allow a full (non weights-only) unpickle if the file needs it (CLI: ckpt_trust=true).

    Returns:
        The `CheckpointFile`.

    Raises:
        FileNotFoundError: nothing is at `path` (the message says where the public files come from).
        ValueError: `path` is a folder, a FIFO, a device or a socket rather than a file; unreadable content.
    """
    path = Path(path).expanduser()  # `init_ckpt=~/x.pth`, `ckpt=~/x.pth`: no shell expands the `~` of a key=value
    if path.is_dir():
        raise ValueError(f"checkpoint {path}: is a folder, expected a checkpoint file (.pth, .ckpt, .safetensors)")
    if not path.is_file():
        # imported only here: the happy path of every loader needs none of the pipeline package it brings along
        from endo3r.export.staging import Kind, describe, what_is_at

        found = what_is_at(path)
        if found.kind is Kind.NOTHING:  # a dangling link too: nothing to read there either way
            raise FileNotFoundError(f"checkpoint file {path} not found. Public weights: {SOURCES}")
        # a FIFO would block torch.load until someone writes to it, /dev/null reads as an empty (corrupt) file
        raise ValueError(f"checkpoint {path}: is {describe(found)}, expected a checkpoint file")
    if is_safetensors(path):
        try:
            from safetensors.torch import load_file
        except ImportError as err:
            raise ValueError(f"{path}: reading .safetensors needs the 'safetensors' package") from err
        return CheckpointFile(str(path), load_file(str(path)))
    top = load_torch_file(path, trust)
    sd, args, config, metric, step, epoch = top, None, None, None, None, None
    if isinstance(top, dict):
        config, metric = _recorded_config(top), _recorded_metric(top)
        step, epoch = _recorded_count(top, "global_step"), _recorded_count(top, "epoch")
        if isinstance(top.get("model"), dict):
            if isinstance(top.get("args"), argparse.Namespace):
                args = getattr(top["args"], "model", None)
            sd = top["model"]
        elif isinstance(top.get("state_dict"), dict):
            sd = _strip_module_prefix(top["state_dict"])
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"{path}: expected a state dict (or a dict with 'model'/'state_dict'), got {type(sd)}")
    return CheckpointFile(
        str(path), dict(sd), args=args, model_config=config, metric=metric, global_step=step, epoch=epoch
    )


def nonfinite_tensors(tensors: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors of `tensors` (a state dict, gradients) holding a NaN or inf."""
    # A sum is NaN or inf wherever an element is, at a fraction of isfinite's cost (a full ViT-L checkpoint took
    # seconds); only a sum that overflowed from finite elements needs the element-wise check.
    return [
        k
        for k, v in tensors.items()
        if v.is_floating_point() and not bool(v.sum().isfinite()) and not bool(torch.isfinite(v).all())
    ]


def check_finite(ckpt: CheckpointFile) -> None:
    """Refuse a checkpoint whose weights hold a NaN or inf (e.g. saved after training diverged).

    Such a network runs without an error and predicts NaN everywhere, so every camera fit fails and a run of it
    would look like one of a bad clip rather than of a broken file.

    Raises:
        ValueError: naming the file, how many tensors are non-finite and the first few of them.
    """
    bad = nonfinite_tensors(ckpt.state_dict)
    if bad:
        raise ValueError(
            f"{ckpt.path}: {len(bad)} of its {len(ckpt.state_dict)} weight tensors hold NaN or inf (e.g. "
            f"{', '.join(bad[:3])}); such a network predicts no usable depth or camera: use a checkpoint saved "
            "before the training diverged"
        )


def _as_checkpoint(source: str | Path | CheckpointFile, trust: bool) -> CheckpointFile:
    return source if isinstance(source, CheckpointFile) else read_checkpoint(source, trust)


def _block_count(sd: dict, prefix: str) -> int:
    """Blocks of a ModuleList in a state dict (`enc_blocks.0...` .. `enc_blocks.23...` -> 24)."""
    rests = [k[len(prefix) :] for k in sd if k.startswith(prefix)]
    idx = {int(r.split(".", 1)[0]) for r in rests if r[:1].isdigit()}
    return max(idx) + 1 if idx else 0


def match_model_configs(source: str | Path | CheckpointFile, trust: bool = False) -> list[str]:
    """Names of the `configs/model/*.yaml` whose backbone fits a checkpoint's weights (patch size, widths, depths),
    for files that do not record their config (a released or exported `{'model': ...}`); full first.

    Only shapes are compared, so a file of another architecture matches none. `source` is a file, or one already
    read (`read_checkpoint`: not read again).
    """
    from endo3r.model.config import load_model_config
    from endo3r.paths import configs_dir

    sd = {k.removeprefix(BACKBONE_PREFIX): v for k, v in _as_checkpoint(source, trust).state_dict.items()}
    patch, dec = sd.get("patch_embed.proj.weight"), sd.get("decoder_embed.weight")
    if patch is None or dec is None:
        return []
    found = {
        "enc_embed_dim": patch.shape[0],
        "patch_size": patch.shape[-1],
        "dec_embed_dim": dec.shape[0],
        "enc_depth": _block_count(sd, "enc_blocks."),
        "dec_depth": _block_count(sd, "dec_blocks."),
    }
    names = []
    for yaml in sorted((configs_dir() / "model").glob("*.yaml"), key=lambda q: (q.stem != "full", q.stem)):
        cfg = load_model_config(yaml)
        if all(getattr(cfg, k) == v for k, v in found.items()):
            names.append(yaml.stem)
    return names


def _strip_module_prefix(sd: dict) -> dict:
    """Drop the attribute name a wrapper module stored the network under (Lightning: `net.`), when every key has it."""
    heads = {k.split(".", 1)[0] for k in sd}
    if len(heads) == 1 and all("." in k for k in sd) and not heads & {"dust3r", "patch_embed"}:
        (head,) = heads
        return {k[len(head) + 1 :]: v for k, v in sd.items()}
    return sd


def _adapt_prefix(
    sd: dict[str, torch.Tensor], model_keys: set[str]
) -> tuple[dict[str, torch.Tensor], dict[str, str], list[str], str]:
    """Rename file keys to the model's naming: add or strip `dust3r.` as needed.

    Returns:
        The tensors under model names, the file name of each renamed key (model name -> file name), the file keys
        not offered to the model at all, and the layout.
    """
    file_prefixed = any(k.startswith(BACKBONE_PREFIX) for k in sd)
    model_prefixed = any(k.startswith(BACKBONE_PREFIX) for k in model_keys)
    layout = "spann3r" if file_prefixed else ("dust3r" if "patch_embed.proj.weight" in sd else "other")
    if layout == "dust3r" and model_prefixed:
        origin = {BACKBONE_PREFIX + k: k for k in sd}
        return {m: sd[f] for m, f in origin.items()}, origin, [], layout
    if layout == "spann3r" and not model_prefixed:  # loading the backbone part into a bare DUSt3R module
        origin = {k[len(BACKBONE_PREFIX) :]: k for k in sd if k.startswith(BACKBONE_PREFIX)}
        # the memory modules, and any bare name beside them: a bare DUSt3R has nothing they belong to
        left_out = [k for k in sd if not k.startswith(BACKBONE_PREFIX)]
        return {m: sd[f] for m, f in origin.items()}, origin, left_out, layout
    return dict(sd), {}, [], layout


def _model_config(model: nn.Module):
    from endo3r.model.config import ModelConfig

    cfg = getattr(model, "cfg", None)
    return cfg if isinstance(cfg, ModelConfig) else None


def _adopt_principal_point(model: nn.Module, ckpt: CheckpointFile) -> None:
    # The convention is the weights': a network built from configs/model/ (the public files, which record no
    # config) or with model=<name> over a recorded file must still recover K as it was trained to.
    cfg = _model_config(model)
    if cfg is None or cfg.principal_point == ckpt.principal_point:  # the property refuses an unknown name
        return
    logger.info(
        "%s: principal_point=%s, as its weights were trained (the model config had %s)",
        ckpt.path, ckpt.principal_point, cfg.principal_point,
    )  # fmt: skip
    set_principal_point(model, ckpt.principal_point)


def set_principal_point(model: nn.Module, convention: str) -> None:
    """Give `model` (and each submodule sharing its `ModelConfig`: an `Endo3R`'s `dust3r`) a copy of its config
    with `principal_point=convention`. A copy: the caller's config object may build other networks, whose
    convention is their own weights' business.

    Raises:
        ValueError: `convention` is not a `PRINCIPAL_POINTS` name; the model has no `ModelConfig`.
    """
    cfg = _model_config(model)
    if cfg is None:
        raise ValueError(f"{type(model).__name__} has no ModelConfig (.cfg) to set principal_point on")
    new = replace(cfg, principal_point=convention)  # __post_init__ validates the name
    for m in model.modules():
        if getattr(m, "cfg", None) is cfg:
            m.cfg = new


def load_checkpoint(
    model: nn.Module, path: str | Path | CheckpointFile, trust: bool = False, adopt_principal_point: bool = True
) -> LoadReport:
    """Load whatever matches from a checkpoint file into `model` (an `Endo3R` or a bare `DUSt3R`).

    A DUSt3R/MonST3R file goes under `dust3r.`; it also initialises `pos_patch_embed` from `patch_embed` (as
    Spann3R builds its value encoder's patch embedding) and, for CroCo-style files without `dec_blocks2`, the
    second decoder from the first. Keys with a different shape are skipped and reported. The report names file
    keys as the file has them: each is loaded (listed under its model name), shape-mismatched or unexpected.
    The model gets a copy of its config with the file's `principal_point` (`CheckpointFile.principal_point`,
    `set_principal_point`; the caller's config object is left alone): the weights come with the convention they
    were trained with, so a public file runs at (W/2, H/2) whatever config built the network. Training from the
    file (`adopt_principal_point=False`) keeps the model's own convention, which its criterion fits.

    Args:
        model: the module to fill (in place).
        path: checkpoint file, or one already read (`read_checkpoint`: not read again).
        trust: allow a full (non weights-only) unpickle if the file needs it.
        adopt_principal_point: give the model the file's `principal_point` (False: leave its config alone).

    Returns:
        The `LoadReport`.
    """
    ckpt = _as_checkpoint(path, trust)
    path = ckpt.path
    if adopt_principal_point:
        _adopt_principal_point(model, ckpt)
    own = model.state_dict()
    # a copy under model names: the renames and copies below leave `ckpt` as read
    sd, origin, left_out, layout = _adapt_prefix(ckpt.state_dict, set(own))
    report = LoadReport(path=path, layout=layout, args=ckpt.args, global_step=ckpt.global_step, epoch=ckpt.epoch)
    pre = BACKBONE_PREFIX if any(k.startswith(BACKBONE_PREFIX) for k in own) else ""
    copies: dict[str, str] = {}  # model key -> the model-named key whose file tensor it takes
    if layout == "dust3r":
        for k in list(sd):
            if k.startswith(pre + "patch_embed.") and "pos_patch_embed." + k[len(pre + "patch_embed.") :] in own:
                tgt = "pos_patch_embed." + k[len(pre + "patch_embed.") :]
                if tgt not in sd:
                    sd[tgt] = sd[k]
                    copies[tgt] = k
        if not any(k.startswith(pre + "dec_blocks2.") for k in sd):
            for k in list(sd):
                if k.startswith(pre + "dec_blocks."):
                    tgt = pre + "dec_blocks2." + k[len(pre + "dec_blocks.") :]
                    sd[tgt] = sd[k]
                    copies[tgt] = k
    to_load = {}
    unexpected = list(left_out)
    for k, v in sd.items():
        if k not in own:
            if k not in copies:  # a copy's source is a file key, reported on its own
                unexpected.append(origin.get(k, k))
        elif tuple(v.shape) != tuple(own[k].shape):
            report.mismatched.append((k, tuple(v.shape), tuple(own[k].shape)))
        else:
            to_load[k] = v
    file_order = {k: i for i, k in enumerate(ckpt.state_dict)}
    report.unexpected = sorted(unexpected, key=file_order.__getitem__)
    report.initialised = {tgt: origin.get(k, k) for tgt, k in copies.items() if tgt in to_load}
    model.load_state_dict(to_load, strict=False)
    # Aliased tensors (DPT layer{i}_rn / layer_rn.{i}) are set by loading either name.
    groups: dict[int, list[str]] = {}
    for k, v in model.state_dict(keep_vars=True).items():
        groups.setdefault(id(v), []).append(k)
    set_ids = {id_ for id_, names in groups.items() if any(n in to_load for n in names)}
    report.loaded = sorted(k for id_ in set_ids for k in groups[id_])
    report.missing = [k for id_, names in groups.items() if id_ not in set_ids for k in names]
    logger.info(report.summary())
    if report.mismatched:
        logger.warning(
            "%s: %d shape-mismatched keys skipped, e.g. %s", path, len(report.mismatched), report.mismatched[0]
        )
    return report
