"""Share a trained network: a `make train` checkpoint to the public Spann3R / Endo3R layout.

    python -m endo3r.export.checkpoint runs/<mix>/<exp>/checkpoints/last.ckpt endo3r_mine.pth

The output holds `{'model': state_dict, 'model_config': {...}}` (and `'metric': True`): the weights in fp32 with
the public parameter names (the Lightning wrapper's `net.` prefix stripped), which `torch.load(weights_only=True)`
reads and every consumer of the released `endo3r.pth` accepts (they read `ckpt['model']` only), and the `ModelConfig`
the checkpoint was trained with, so `reconstruct ckpt=mine.pth` builds that network instead of guessing among configs
of the same shapes (tiny and tiny160), and recovers its cameras about the principal point it was trained with
(`ModelConfig.principal_point`). A source that records no config gets `--model <name>`'s (with the "half_size"
principal point of the files that record none), or none, with a warning.
`metric: True` records that training supervised the metric scale (the training config's `loss.options.metric_scale`
with a non-zero L_conf weight), so `reconstruct` can label its outputs mm (`CheckpointFile.metric`, read with the
weights by `endo3r.options.load_network`); any other file gets no
`metric` key: its scale is the network's own (released files record nothing either).
The optimiser state and the rest of the training checkpoint stay behind (a full-model last.ckpt is ~3x larger).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

from endo3r.model.checkpoint import METRIC_KEY, metric_from_hparams

log = logging.getLogger(__name__)

__all__ = ["METRIC_KEY", "export_weights", "main", "metric_from_hparams"]


def export_weights(ckpt: str | Path, out: str | Path, model: str | None = None, trust: bool = False) -> Path:
    """Write the network weights of a checkpoint, and its model config, as `{'model': ..., 'model_config': ...}`.

    Args:
        ckpt: a `make train` last.ckpt, or any file `endo3r.model.checkpoint.read_checkpoint` reads.
        out: destination file (written atomically).
        model: a model config name under configs/model/ or a YAML path, recorded instead of the one `ckpt` holds
            (needed for files that hold none); None = `ckpt`'s own. Its `principal_point` is `ckpt`'s
            (`CheckpointFile.principal_point`: "half_size" for a file that records none), never the YAML's.
        trust: allow a full (non weights-only) unpickle of `ckpt` if it needs it (only for files you trust).

    Returns:
        `out` as a Path.

    Raises:
        ValueError: unreadable `ckpt`, weights holding NaN or inf, an unknown `model`, or a `model` the weights do
            not fit (a tensor of another shape) or do not fill (a parameter the file has no tensor for).
    """
    from endo3r.model.checkpoint import MODEL_CONFIG_KEY, check_finite, read_checkpoint
    from endo3r.model.config import ModelConfig, load_model_config
    from pipeline import atomic_write

    _check_out(Path(out))
    source = read_checkpoint(ckpt, trust)  # one read: weights, recorded config and metric flag
    check_finite(source)  # a shared file of NaN weights would pass for a working network
    sd = source.state_dict
    if model is not None:
        # `model` names the structure; the principal-point convention stays the weights' (`principal_point`)
        config = {**load_model_config(model).to_dict(), "principal_point": source.principal_point}
        _check_fits(sd, config, ckpt, model)
    else:
        config = source.model_config
        if config is not None:
            config = ModelConfig(**config).to_dict()  # validated and complete (defaults of newer fields filled)
    _check_names(sd, config or load_model_config("tiny").to_dict(), ckpt)
    metric = source.metric
    # No clone: the DPT head's aliased names (layer{i}_rn / layer_rn.{i}) keep sharing one tensor in the file.
    payload: dict = {"model": {k: v.detach().to(torch.float32) for k, v in sd.items()}}
    if config is not None:
        payload[MODEL_CONFIG_KEY] = config
    else:
        log.warning("%s records no model config: %s will not either (pass --model <name> to record one)", ckpt, out)
    if metric:  # only then: a file without the key is what it was (the released layout), of unknown scale
        payload[METRIC_KEY] = True
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out) as tmp:
        torch.save(payload, tmp)
    log.info("wrote %d tensors (%.2f MB) to %s", len(payload["model"]), out.stat().st_size / 2**20, out)
    return out


def _check_out(out: Path) -> None:
    """Refuse an output path that is a folder or lies under a file, before the checkpoint is read."""
    if out.is_dir():
        raise ValueError(f"out {out}: is a folder, expected the path of the .pth file to write (e.g. {out}/mine.pth)")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"out {out}: {parent} is a file, expected a folder to write into")
            break


def _check_names(sd: dict[str, torch.Tensor], config: dict, ckpt: str | Path) -> None:
    """Refuse weights none of whose names is an Endo3R parameter (another network's file would export as garbage).

    Names do not depend on the model's size except for block indices past the smallest config's depth, so the
    recorded config (or tiny's) serves to tell an Endo3R / DUSt3R / Spann3R file from another model's.
    """
    from endo3r.model.checkpoint import BACKBONE_PREFIX
    from endo3r.model.config import ModelConfig
    from endo3r.model.endo3r import Endo3R

    with torch.device("meta"):
        own = set(Endo3R(ModelConfig(**config)).state_dict())
    if not any(k in own or BACKBONE_PREFIX + k in own for k in sd):
        raise ValueError(
            f"{ckpt}: none of its {len(sd)} tensors is an Endo3R / DUSt3R / Spann3R parameter "
            f"(e.g. {next(iter(sd), '')!r}; expected names like {BACKBONE_PREFIX}patch_embed.proj.weight): "
            "another model's weights?"
        )


def _check_fits(sd: dict[str, torch.Tensor], config: dict, ckpt: str | Path, name: str) -> None:
    """Refuse to record a config whose network the weights do not fit (it would mislabel the file): a tensor of
    another shape, or a parameter of the network the file has no tensor for (a deeper config fits every tensor of a
    shallower file, and `reconstruct` would run its extra blocks randomly initialised)."""
    from endo3r.model.checkpoint import BACKBONE_PREFIX
    from endo3r.model.config import ModelConfig
    from endo3r.model.endo3r import Endo3R

    with torch.device("meta"):  # shapes only: no memory for the full model's weights
        own = Endo3R(ModelConfig(**config)).state_dict(keep_vars=True)
    file_prefixed = any(k.startswith(BACKBONE_PREFIX) for k in sd)
    filled = set()
    for k, v in sd.items():
        key = k if file_prefixed or k in own else BACKBONE_PREFIX + k
        if key in own and tuple(own[key].shape) != tuple(v.shape):
            raise ValueError(
                f"{ckpt}: its weights do not fit model={name} (e.g. {k}: file {tuple(v.shape)}, "
                f"model {tuple(own[key].shape)})"
            )
        filled.add(key)
    # the DPT head's aliased names (layer{i}_rn / layer_rn.{i}) are one tensor: a file holding either name fills it
    aliases: dict[int, list[str]] = {}
    for key, tensor in own.items():
        aliases.setdefault(id(tensor), []).append(key)
    missing = [names[0] for names in aliases.values() if filled.isdisjoint(names)]
    if missing:
        raise ValueError(
            f"{ckpt}: its weights do not fill model={name}: {len(missing)} of its {len(aliases)} parameters have no "
            f"tensor in the file (e.g. {', '.join(missing[:3])}); pass the model config the weights were trained with"
        )


def main(argv: list[str] | None = None, prog: str = "python -m endo3r.export.checkpoint") -> int:
    """CLI entry; returns the exit status."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("ckpt", help="training checkpoint (runs/<mix>/<exp>/checkpoints/last.ckpt) or any loadable file")
    p.add_argument("out", help="output .pth")
    p.add_argument(
        "--model",
        default=None,
        help="model config (configs/model/<name> or a YAML) to record; default: the one the checkpoint records",
    )
    p.add_argument("--trust", action="store_true", help="allow a full unpickle of ckpt (only for files you trust)")
    a = p.parse_args(argv)
    try:
        path = export_weights(a.ckpt, a.out, model=a.model, trust=a.trust)
    except (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, PermissionError) as e:
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2
    print(f"weights in {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
