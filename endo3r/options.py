"""Building a `Reconstructor` from `key=value` options, shared by every command that runs the online loop.

`ReconstructorOptions` is the typed schema of those options (checkpoint, model config, memory policy, flow, cameras,
device, precision, compile, pipeline, field of view); `load_network` builds the network and loads its checkpoint
from one read of the file, returning it with what the checkpoint says of its outputs (`LoadedModel`; `load_model`
is its network alone),
`build_reconstructor` wraps it in an `endo3r.reconstruct.Reconstructor`, and `parse_options` turns a command line
into any such dataclass schema. `python -m endo3r.reconstruct`, `endo3r.evaluation.evaluate` and `endo3r.demo`
subclass the schema with their own options.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import logging
import sys
import textwrap
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from omegaconf import OmegaConf
from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

from endo3r.cli import print_help
from endo3r.model.endo3r import Endo3R
from pipeline.config import check_keys, config_error_line, parse_overrides

if TYPE_CHECKING:  # endo3r.reconstruct imports this module (its CLI schema subclasses ReconstructorOptions)
    from endo3r.model.checkpoint import LoadReport
    from endo3r.reconstruct import Reconstructor

logger = logging.getLogger(__name__)

__all__ = [
    "AMP_DTYPES",
    "LoadedModel",
    "ReconstructorOptions",
    "build_reconstructor",
    "check_device",
    "field_docs",
    "load_model",
    "load_network",
    "options_help",
    "parse_options",
]


@dataclass
class ReconstructorOptions:
    """How to build a `Reconstructor` from the command line (shared by reconstruct, evaluate)."""

    ckpt: str | None = None
    """Checkpoint (DUSt3R / MonST3R / Spann3R / Endo3R); required unless random_init=true."""
    ckpt_trust: bool = False
    """Allow a full unpickle of the checkpoint (only for files you trust)."""
    random_init: bool = False
    """Run with random weights of `model` (full when unset) instead of a checkpoint (demo / smoke test only)."""
    seed: int = 0
    """Seed of the random weights with random_init=true (0..2**64-1): the same seed gives the same weights and
    outputs."""
    model: str | None = None
    """Model config name under configs/model/ or a YAML path; null = the one the checkpoint records (a training
    last.ckpt or its export), else the one its weights' shapes fit (full for the public files)."""
    policy: str = "endo3r"
    """Memory policy name: endo3r (the paper), endo3r_released, spann3r, append_all (unbounded: training's)."""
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


@dataclass
class LoadedModel:
    """The network of a command's options and what its checkpoint says of its outputs (`load_network`)."""

    model: Endo3R
    """The network, its weights loaded (its config is `model.cfg`)."""
    metric: bool = False
    """Whether it predicts millimetres (the checkpoint records metric scale), for the `units` an output folder
    states; False for random weights and for files that record nothing (the released checkpoints)."""
    report: LoadReport | None = None
    """What loading the checkpoint did (None for random weights)."""


def load_model(opts: ReconstructorOptions, prog: str) -> Endo3R:
    """The network of `opts` (`load_network`'s, for callers that need no more)."""
    return load_network(opts, prog).model


def load_network(opts: ReconstructorOptions, prog: str) -> LoadedModel:
    """The network of `opts`: its config, and its checkpoint unless random weights were asked for, from one read
    of the file (the config it records, the shapes it fits, its weights and its `metric` record all come from it;
    `ckpt_trust` applies to that read).

    With `model` unset, a checkpoint that records its config brings it: a `make train` last.ckpt (its
    `hyper_parameters`) and a file exported from one (`model_config` beside `model`), so
    `ckpt=runs/<mix>/<exp>/checkpoints/last.ckpt` or its export is all a trained run needs; any other file gets the
    config in configs/model/ whose shapes fit its weights (full for the public checkpoints). Random weights
    (random_init=true, no ckpt) are of `model`, full when it is unset.

    Raises:
        ValueError: no ckpt without random_init, or both; weights holding NaN or inf (`check_finite`); weights whose
            shapes do not fit the model built (naming the config that would fit), which would otherwise leave those
            layers random.
    """
    from endo3r.model.checkpoint import check_finite, load_checkpoint, match_model_configs, read_checkpoint
    from endo3r.model.config import ModelConfig, load_model_config

    check_network_options(opts, prog)  # before a checkpoint of up to 2 GB is read
    # the one read (memory-mapped): the rest below looks at this, not at the file
    ckpt = read_checkpoint(opts.ckpt, trust=opts.ckpt_trust) if opts.ckpt is not None else None
    if ckpt is not None:
        check_finite(ckpt)  # before the model is built
    recorded = ckpt.model_config if ckpt is not None and opts.model is None else None
    name = opts.model
    if recorded is None and name is None and ckpt is not None:
        fits = match_model_configs(ckpt)
        name = fits[0] if fits else "full"
        if len(fits) > 1:  # same shapes, other settings (e.g. tiny and tiny160 differ in img_size only)
            logger.warning(
                "%s: its weights fit model=%s and also %s; using %s (pass model=<name> to choose)",
                opts.ckpt, name, ", ".join(fits[1:]), name,
            )  # fmt: skip
        elif fits:
            logger.info("%s: its weights fit model=%s", opts.ckpt, name)
    if recorded is not None:
        try:
            cfg = ModelConfig(**recorded)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"{prog}: {opts.ckpt} records a model config that is not a ModelConfig ({err}); pass model=<name>"
            ) from err
        logger.info("%s: using the model config it records", opts.ckpt)
        built = "the model config it records"
    else:
        name = name or "full"
        cfg = load_model_config(name)
        built = f"model={name}"
    if opts.random_init:
        with torch.random.fork_rng(devices=[]):  # reproducible weights without reseeding the caller's stream
            torch.manual_seed(opts.seed)
            model = Endo3R(cfg)
    else:
        model = Endo3R(cfg)
    report = None
    if ckpt is not None:
        report = load_checkpoint(model, ckpt)  # logs its own summary
        if not report.loaded and not report.mismatched:
            # every layer would stay random and the run would look like a working one
            example = f" (e.g. {report.unexpected[0]!r})" if report.unexpected else ""
            raise ValueError(
                f"{prog}: {opts.ckpt}: none of its tensors is a parameter of the model{example}; expected a DUSt3R / "
                "MonST3R / Spann3R / Endo3R checkpoint, not another network's weights"
            )
        if report.mismatched:
            key, got, want = report.mismatched[0]
            fits = match_model_configs(ckpt)
            hint = f"pass model={fits[0]}" if fits else "no config in configs/model/ fits it"
            raise ValueError(
                f"{prog}: {opts.ckpt} does not fit {built}: {len(report.mismatched)} tensors differ in "
                f"shape (e.g. {key}: file {tuple(got)}, model {tuple(want)}), so they would stay random; {hint}"
            )
    else:
        unset = "" if opts.model is not None else " (model= unset: the default; model=tiny runs far faster)"
        logger.warning(
            "random_init=true: the %s model%s has random weights; outputs test the plumbing only", name, unset
        )
    # the file's mapped tensors go with `ckpt` here: the model holds copies
    return LoadedModel(model, metric=ckpt is not None and ckpt.metric is True, report=report)


def check_network_options(opts: ReconstructorOptions, prog: str) -> None:
    """ValueError for network options that cannot load anything (ckpt= and random_init=true, neither of them, a seed
    out of range, an unusable device, a ckpt= that is a folder, FIFO or device), FileNotFoundError for a ckpt= file
    that is not there (both in `read_checkpoint`'s words): `load_network` checks them first, and a command with slow
    checks of its own (the evaluation's data) calls this before them, so none of these waits for those."""
    if opts.ckpt is not None and opts.random_init:  # one of them would be ignored without a word
        raise ValueError(
            f"{prog}: ckpt={opts.ckpt} and random_init=true: pass one (random_init=true runs random weights, not the "
            "checkpoint's)"
        )
    if opts.ckpt is None and not opts.random_init:
        raise ValueError(f"{prog}: ckpt=<file> is required (or random_init=true for a smoke test)")
    if opts.random_init:
        check_seed(opts.seed, prog)
    check_device(opts.device)
    if opts.ckpt is not None:
        from endo3r.model.checkpoint import read_checkpoint

        # read_checkpoint refuses a missing file (or a folder) before it reads a byte: asked only then, it says so
        # in its own words (with where the public weights are) and never loads anything here
        if not Path(opts.ckpt).expanduser().is_file():
            read_checkpoint(opts.ckpt)


def check_seed(seed: int, prog: str) -> None:
    """ValueError naming `seed=` unless it is in 0..2**64-1: torch.manual_seed takes 64 bits, and beyond them fails
    with "Overflow when unpacking long long", naming no option."""
    if not 0 <= seed < 2**64:
        raise ValueError(f"{prog}: seed={seed}: expected an integer in 0..2**64-1 (torch takes 64-bit seeds)")


def build_reconstructor(model: Endo3R, opts: ReconstructorOptions, flow: str | None | bool = True) -> Reconstructor:
    """A fresh `Reconstructor` over `model` with the policy, flow and cameras of `opts` (`flow` overrides it)."""
    from endo3r.reconstruct import Reconstructor  # here: endo3r.reconstruct imports this module

    if opts.precision not in AMP_DTYPES:
        raise ValueError(f"precision={opts.precision!r}: expected one of {sorted(AMP_DTYPES)}")
    check_device(opts.device)
    from endo3r.backends import WeightsNotFoundError

    chosen = opts.flow if flow is True else flow
    try:
        return Reconstructor(
            model,
            opts.policy,
            opts.policy_params,
            device=opts.device,
            pnp=opts.pnp,
            flow=chosen,
            flow_params=opts.flow_params,
            amp_dtype=AMP_DTYPES[opts.precision],
            compile=opts.compile,
            pipeline=opts.pipeline,
            fov=opts.fov,
            fov_params=opts.fov_params,
            intrinsics=opts.intrinsics,
        )
    except WeightsNotFoundError as err:  # the backend cannot know the key: here it is flow_params.weights
        raise WeightsNotFoundError(f"flow={chosen} (set flow_params.weights=<file>): {err}") from err


def check_device(device: str) -> torch.device:
    """`device=` as a torch device that exists here.

    Raises:
        ValueError: a name torch does not know, or a CUDA / MPS device this machine lacks (torch would otherwise fail
            at the first tensor moved there, with a driver message).
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device={device!r}: not a torch device; expected cpu, cuda, cuda:<index> or mps") from err
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"device={device!r}: torch sees no CUDA GPU on this machine; use device=cpu")
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"device={device!r}: this machine has {count} CUDA GPU(s), cuda:0 .. cuda:{count - 1}")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device={device!r}: MPS (Apple GPU) is not available here; use device=cpu")
    return dev


HELP_FLAGS = ("-h", "--help")
"""Arguments that ask a key=value command for its help instead of running it."""


def field_docs(schema: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass's fields: the string literal under each field, subclasses winning.

    Read from the source of every class in the MRO (`inspect.getsource` + `ast`); a class whose source cannot be
    found (built in a REPL, frozen) contributes nothing.
    """
    docs: dict[str, str] = {}
    for cls in reversed(schema.__mro__):
        if cls is object or not dataclasses.is_dataclass(cls):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = next((n.body for n in tree.body if isinstance(n, ast.ClassDef)), [])
        for node, after in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs


def _field_types(schema: type) -> dict[str, object]:
    # resolved where possible, so nested dataclass fields can be recognised; else the annotation as written
    try:
        hints = typing.get_type_hints(schema)
    except Exception:  # noqa: BLE001 - an annotation naming a TYPE_CHECKING-only type: keep the strings
        hints = {}
    return {f.name: hints.get(f.name, f.type) for f in dataclasses.fields(schema)}


def _nested_schema(tp: object) -> type | None:
    return tp if isinstance(tp, type) and dataclasses.is_dataclass(tp) else None


def _type_text(f: dataclasses.Field) -> str:
    tp = f.type
    if isinstance(tp, str):
        return tp
    return tp.__name__ if isinstance(tp, type) else str(tp).replace("typing.", "")


def _default_text(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return "(required)"
    if value == "???":  # omegaconf's mandatory marker
        return "(required)"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if dataclasses.is_dataclass(value):
        return "(see below)"
    return repr(value) if isinstance(value, str) and (value == "" or " " in value) else str(value)


def _help_lines(schema: type, prefix: str, values: dict | None = None) -> list[str]:
    lines: list[str] = []
    docs = field_docs(schema)
    types = _field_types(schema)
    nested: list[tuple[str, type, dict | None]] = []
    for f in dataclasses.fields(schema):
        if values is not None and f.name in values and not isinstance(values[f.name], dict):
            shown = json.dumps(values[f.name]) if not isinstance(values[f.name], str) else values[f.name]
        else:
            shown = _default_text(f)
        lines.append(f"  {prefix}{f.name}: {_type_text(f)} = {shown}")
        lines += [f"      {line}" for line in docs.get(f.name, "").splitlines()]
        sub = _nested_schema(types[f.name])
        if sub is not None:
            sub_values = values.get(f.name) if values is not None and isinstance(values.get(f.name), dict) else None
            nested.append((f"{prefix}{f.name}.", sub, sub_values))
    for sub_prefix, sub, sub_values in nested:
        lines += ["", f"  {sub_prefix}* ({sub.__name__}):"] + _help_lines(sub, sub_prefix, sub_values)
    return lines


def options_help(schema: type, prog: str, values: dict | None = None) -> str:
    """The `--help` text of a key=value command: usage, the schema's summary, then every field (inherited ones
    too, in declaration order; nested dataclasses as `outer.inner`) with its type, default and docstring.

    `values` (a nested dict, e.g. a composed config) replaces the schema's defaults where the command's effective
    values come from config files rather than from the dataclass."""
    summary = (inspect.getdoc(schema) or "").split("\n\n", 1)[0]
    lines = [f"usage: {prog} key=value ...", ""]
    if summary:
        lines += [summary, ""]
    lines += ["options (key: type = default):"]
    lines += _help_lines(schema, "", values)
    lines += ["", "Values are YAML: key=null, flags=true, items=[a,b], params={k: v}."]
    return "\n".join(lines)


def parse_options(schema: type, argv: list[str], prog: str):
    """`key=value` arguments into the dataclass `schema`.

    `-h` / `--help` prints `options_help` and exits 0; the keys go through `pipeline.config.check_keys`, the one
    check of a config layer's keys that prepare and training use too: an unknown key fails naming the valid keys
    and the closest one, a mapping given to a list key or a list to a mapping key names the key and its form on the
    command line (`export.colmap=1`: `export=[colmap]`).

    Raises:
        SystemExit: (code 0) after printing the help.
        ValueError: an argument that is not key=value, an unknown key, a container of the wrong kind, or a value
            omegaconf refuses (naming `prog`, pointing at its --help).
    """
    argv = [str(a) for a in argv]
    if any(a in HELP_FLAGS for a in argv):
        print_help(options_help(schema, prog))
        raise SystemExit(0)
    given = parse_overrides(argv, prog, resolve=False, hint=f"see {prog} --help")
    try:
        check_keys(given, schema, prog, yaml_files=False)  # these options come from the command line alone
    except ValueError as err:
        raise ValueError(f"{err} (see {prog} --help)") from err
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(schema), given)
        return OmegaConf.to_object(cfg)  # the schema's instance, nested dataclasses as instances too
    except MissingMandatoryValue as err:  # omegaconf's own text runs over three lines of internals
        key = getattr(err, "full_key", None) or "?"
        raise ValueError(f"{prog}: missing required option {key}=... (see {prog} --help)") from err
    except OmegaConfBaseException as err:
        raise ValueError(f"{prog}: {config_error_line(err, given)} (see {prog} --help)") from err
    except Exception as err:
        raise ValueError(f"{prog}: {err}") from err


def run_cli(main, prog: str, argv: list[str] | None = None) -> int:
    """Run a key=value command's `main(argv)` for `python -m`, as `endo3r <command>` runs it
    (`endo3r.cli.run_guarded`: one line and exit status 2 for an input error, 1 for a full disk or read-only output,
    130 / 143 for Ctrl-C / SIGTERM); returns the exit status."""
    from endo3r.cli import run_guarded

    return run_guarded(lambda: main(list(sys.argv[1:] if argv is None else argv)), prog)
