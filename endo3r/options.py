"""Building a `Reconstructor` from `key=value` options, shared by every command that runs the online loop.

`ReconstructorOptions` is the typed schema of those options (checkpoint, model config, memory policy, flow, cameras,
device, precision, compile, pipeline, field of view); `load_model` builds the network and loads its checkpoint,
`build_reconstructor` wraps it in an `endo3r.reconstruct.Reconstructor`, and `parse_options` turns a command line
into any such dataclass schema. `python -m endo3r.reconstruct`, `endo3r.evaluation.evaluate` and `endo3r.demo`
subclass the schema with their own options.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from omegaconf import OmegaConf

from endo3r.model.endo3r import Endo3R

if TYPE_CHECKING:  # endo3r.reconstruct imports this module (its CLI schema subclasses ReconstructorOptions)
    from endo3r.reconstruct import Reconstructor

logger = logging.getLogger(__name__)

__all__ = ["AMP_DTYPES", "ReconstructorOptions", "build_reconstructor", "load_model", "parse_options"]


@dataclass
class ReconstructorOptions:
    """How to build a `Reconstructor` from the command line (shared by reconstruct, evaluate)."""

    ckpt: str | None = None
    """Checkpoint (DUSt3R / MonST3R / Spann3R / Endo3R); required unless random_init=true."""
    ckpt_trust: bool = False
    """Allow a full unpickle of the checkpoint (only for files you trust)."""
    random_init: bool = False
    """Run with random weights (demo / smoke test only)."""
    model: str | None = None
    """Model config name under configs/model/ or a YAML path; null = the one a training checkpoint (last.ckpt)
    records, else full."""
    policy: str = "endo3r"
    """Memory policy name: endo3r (the paper), endo3r_released, spann3r."""
    policy_params: dict = field(default_factory=dict)
    """Parameters of the memory policy."""
    flow: str | None = "dis"
    """Flow backend of the memory's uncertainty check: dis, raft, or null."""
    flow_params: dict = field(default_factory=dict)
    """Parameters of the flow backend (e.g. weights=raft_large.pth for raft)."""
    pnp: dict = field(default_factory=dict)
    """Camera recovery options (backend: pycolmap | opencv | gauss_newton, ...)."""
    device: str = "cpu"
    """torch device."""
    precision: str = "fp32"
    """Network arithmetic: fp32, or bf16 / fp16 autocast (heads, cameras and memory checks stay fp32)."""
    compile: str | None = None
    """torch.compile mode of the network's fixed-shape parts (reduce-overhead = CUDA graphs on a GPU); null = eager."""
    pipeline: bool = False
    """Run the cameras and the memory check on a worker thread, overlapping the next network step (Reconstructor)."""
    fov: bool = True
    """Detect the scope's field of view (black surround) and keep pixels outside it out of K, T_wc, depth and PLY."""
    fov_params: dict = field(default_factory=dict)
    """Field-of-view detection (endo3r.backends.fov.FovParams: dark_dn, blur_px, margin_px, min_outside_fraction)."""
    intrinsics: list[float] | None = None
    """A calibrated camera [fx, fy, cx, cy] in pixels of the input frames (OpenCV convention), used instead of the
    estimated K; null = Weiszfeld focal and a centred principal point from frame 0's pointmap."""


AMP_DTYPES = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def load_model(opts: ReconstructorOptions, prog: str) -> Endo3R:
    """The network of `opts`: its config, and its checkpoint unless random weights were asked for.

    With `model` unset, a checkpoint written by `make train` brings its own config (its `hyper_parameters`), so
    `ckpt=runs/<mix>/<exp>/checkpoints/last.ckpt` is all a trained run needs; any other file gets the config in
    configs/model/ whose shapes fit its weights (full for the public checkpoints).

    Raises:
        ValueError: no ckpt without random_init; weights whose shapes do not fit the model (naming the config
            that would fit), which would otherwise leave those layers random.
    """
    from endo3r.model.checkpoint import load_checkpoint, match_model_configs, read_model_config
    from endo3r.model.config import ModelConfig, load_model_config

    recorded = read_model_config(opts.ckpt, trust=opts.ckpt_trust) if opts.ckpt and opts.model is None else None
    name = opts.model
    if recorded is None and name is None and opts.ckpt is not None:
        fits = match_model_configs(opts.ckpt, trust=opts.ckpt_trust)
        name = fits[0] if fits else "full"
        if len(fits) > 1:  # same shapes, other settings (e.g. tiny and tiny160 differ in img_size only)
            logger.warning(
                "%s: its weights fit model=%s and also %s; using %s (pass model=<name> to choose)",
                opts.ckpt, name, ", ".join(fits[1:]), name,
            )  # fmt: skip
        elif fits:
            logger.info("%s: its weights fit model=%s", opts.ckpt, name)
    cfg = ModelConfig(**recorded) if recorded is not None else load_model_config(name or "full")
    model = Endo3R(cfg)
    if opts.ckpt is not None:
        report = load_checkpoint(model, opts.ckpt, trust=opts.ckpt_trust)
        logger.info(report.summary())
        if report.mismatched:
            key, got, want = report.mismatched[0]
            fits = match_model_configs(opts.ckpt, trust=opts.ckpt_trust)
            hint = f"pass model={fits[0]}" if fits else "no config in configs/model/ fits it"
            raise ValueError(
                f"{prog}: {opts.ckpt} does not fit model={name or 'full'}: {len(report.mismatched)} tensors differ in "
                f"shape (e.g. {key}: file {tuple(got)}, model {tuple(want)}), so they would stay random; {hint}"
            )
    elif not opts.random_init:
        raise ValueError(f"{prog}: ckpt=<file> is required (or random_init=true for a smoke test)")
    else:
        logger.warning("random_init=true: the %s model has random weights; outputs test the plumbing only", opts.model)
    return model


def build_reconstructor(model: Endo3R, opts: ReconstructorOptions, flow: str | None | bool = True) -> Reconstructor:
    """A fresh `Reconstructor` over `model` with the policy, flow and cameras of `opts` (`flow` overrides it)."""
    from endo3r.reconstruct import Reconstructor  # here: endo3r.reconstruct imports this module

    if opts.precision not in AMP_DTYPES:
        raise ValueError(f"precision={opts.precision!r}: expected one of {sorted(AMP_DTYPES)}")
    return Reconstructor(
        model,
        opts.policy,
        opts.policy_params,
        device=opts.device,
        pnp=opts.pnp,
        flow=opts.flow if flow is True else flow,
        flow_params=opts.flow_params,
        amp_dtype=AMP_DTYPES[opts.precision],
        compile=opts.compile,
        pipeline=opts.pipeline,
        fov=opts.fov,
        fov_params=opts.fov_params,
        intrinsics=opts.intrinsics,
    )


def parse_options(schema: type, argv: list[str], prog: str):
    """`key=value` arguments into the dataclass `schema` (a misspelt key fails listing the valid ones)."""
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(schema), OmegaConf.from_dotlist(list(argv)))
        return schema(**OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True))
    except Exception as err:
        raise ValueError(f"{prog}: {err}") from err
