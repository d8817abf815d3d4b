"""How a stage is declared, what its unit function receives, and what a registry provides."""

from __future__ import annotations

import dataclasses
import importlib
import logging
import re
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_MODULE_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
RAW = "raw"


@dataclass
class NoRuntime:
    """A stage without runtime knobs."""


@dataclass(frozen=True)
class UpstreamUnit:
    """One unit's finished outputs of an upstream stage."""

    dir: Path
    """The unit's folder inside the upstream stage's final cache folder."""
    files: dict[str, Path]
    """Relative path (POSIX, as in the unit record) -> absolute path of each file the unit wrote."""
    info: dict
    """The `info` dict the upstream `run_unit` returned for this unit."""


@dataclass
class UnitContext:
    """Everything `run_unit` gets for one unit."""

    dataset: str
    """Dataset name."""
    unit: str
    """Unit id (a sequence)."""
    params: Any
    """The stage's resolved Params instance (keyed)."""
    runtime: Any
    """The stage's resolved Runtime instance (never keyed)."""
    out_dir: Path
    """Empty folder (inside the stage's .partial folder) where the unit writes its files."""
    inputs: dict[str, Any]
    """"raw" -> `source.open(unit)`; upstream stage name -> UpstreamUnit."""
    log: logging.Logger
    """Logger to report through."""
    progress: bool = True
    """Whether to show progress bars (PrepareConfig.progress): pass `disable=not ctx.progress` to
    `pipeline.progress.progress_bar`."""


@dataclass(frozen=True, kw_only=True)
class StageSpec:
    """Declaration of one stage: a name, a version, its inputs, typed params and one pure per-unit function.

    A stage module defines `SPEC = StageSpec(...)`; the engine only sees the stages of the registry's `STAGES`
    dict (the module named by `registry:` in configs/prepare.yaml; in this project `stages/__init__.py`), keyed by
    `name`, so a new stage must be added there before a dataset's `stages:` list can name it. Its config file
    `configs/stages/<name>.yaml` (`params:` and `runtime:` defaults) is optional.
    """

    name: str
    """Stage name == module name == config name == cache folder."""
    version: int
    """Bumped by hand when the meaning of the output changes; enters the key."""
    inputs: tuple[str, ...]
    """"raw" and/or upstream stage names."""
    Params: type
    """Dataclass of the keyed parameters."""
    Runtime: type = NoRuntime
    """Dataclass of runtime knobs (device, batch size); never keyed."""
    run_unit: Callable[[UnitContext], dict]
    """Processes one unit into files under ctx.out_dir; returns a JSON-serialisable info dict."""
    hashed_files: Callable[[Any], list[Path]] | None = None
    """Given Params, the files whose sha256 enters the key (learned weights)."""
    check_params: Callable[[Any], None] | None = None
    """Given Params, raise ValueError naming the config key for a value no unit can run with (a misspelt backend, a
    stride of 0); called when a dataset is planned, before any unit runs, so a bad value is one error up front
    rather than the same failure in every unit."""
    optional_inputs: tuple[str, ...] = ()
    """Upstream stages read only by datasets that list them (e.g. stereo depth, which monocular data lacks)."""
    code: tuple[str, ...] = ()
    """Dotted modules whose source files enter the key under `strict_code` (the run_unit's module always does)."""

    def __post_init__(self) -> None:
        where = f"StageSpec {self.name!r}"
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name) or self.name == RAW:
            raise ValueError(f"{where}: name must be lower_snake_case and not {RAW!r}")
        if not isinstance(self.version, int) or isinstance(self.version, bool) or self.version < 0:
            raise ValueError(f"{where}: version must be an int >= 0, got {self.version!r}")
        if isinstance(self.inputs, str) or not all(isinstance(i, str) for i in self.inputs):
            raise ValueError(f"{where}: inputs must be a tuple of names, got {self.inputs!r}")
        if not self.inputs:
            raise ValueError(f"{where}: inputs is empty; a stage reads 'raw' or at least one upstream stage")
        object.__setattr__(self, "inputs", tuple(self.inputs))
        # a bare string would become a tuple of its characters, silently reading none of the intended stages
        if isinstance(self.optional_inputs, str) or not all(isinstance(i, str) for i in self.optional_inputs):
            raise ValueError(f"{where}: optional_inputs must be a tuple of stage names, got {self.optional_inputs!r}")
        object.__setattr__(self, "optional_inputs", tuple(self.optional_inputs))
        if RAW in self.optional_inputs or set(self.optional_inputs) & set(self.inputs):
            raise ValueError(f"{where}: optional_inputs must be stages not already in inputs")
        if self.name in self.inputs or self.name in self.optional_inputs:
            raise ValueError(f"{where}: a stage cannot be its own input")
        for attr in ("Params", "Runtime"):
            cls = getattr(self, attr)
            if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
                raise ValueError(f"{where}: {attr} must be a dataclass type, got {cls!r}")
        if not callable(self.run_unit):
            raise ValueError(f"{where}: run_unit must be callable")
        for attr in ("hashed_files", "check_params"):
            if getattr(self, attr) is not None and not callable(getattr(self, attr)):
                raise ValueError(f"{where}: {attr} must be callable or None")
        if isinstance(self.code, str) or not all(isinstance(m, str) and _MODULE_RE.match(m) for m in self.code):
            raise ValueError(
                f"{where}: code must be a tuple of dotted module names (e.g. ('pkg.backend',)), got {self.code!r}"
            )
        object.__setattr__(self, "code", tuple(self.code))

    @property
    def upstream(self) -> tuple[str, ...]:
        """Required inputs that are stages (not raw)."""
        return tuple(i for i in self.inputs if i != RAW)

    @property
    def code_modules(self) -> tuple[str, ...]:
        """The stage's own module (where run_unit is defined) followed by the declared `code`, without repeats."""
        own = getattr(self.run_unit, "__module__", None)
        return tuple(dict.fromkeys(([own] if own else []) + list(self.code)))

    def inputs_in(self, stages: Collection[str]) -> tuple[str, ...]:
        """The inputs this stage reads in a dataset whose stage list is `stages`: required plus present optional."""
        return self.inputs + tuple(i for i in self.optional_inputs if i in stages)


@runtime_checkable
class Source(Protocol):
    """A raw dataset as the engine sees it (provided by the project's registry)."""

    def units(self) -> list[str]:
        """Unit ids (sequences)."""

    def files(self, unit: str) -> list[Path]:
        """The raw files of a unit, for fingerprinting."""

    def open(self, unit: str) -> Any:
        """What `run_unit` receives as inputs["raw"]."""

    # Optional: `materialize(progress: bool) -> None` makes the raw data exist (e.g. renders a generated dataset;
    # `progress` is `PrepareConfig.progress`, for its bars). Only `prepare` calls it, before listing units;
    # `status`, `gc` and `--dry-run` never do, since they must write nothing.


@dataclass
class Registry:
    """The stages and the source factory of a project (normally read from a module)."""

    STAGES: dict[str, StageSpec]
    """Stage name -> spec."""
    make_source: Callable[[str, dict], Any]
    """(dataset name, its `source:` config) -> Source."""
    name: str = field(default="<programmatic>")
    """Where it came from (module name), for messages."""


def load_registry(obj: Any) -> Registry:
    """A Registry from a module name, a module / object with STAGES and make_source, or a Registry.

    Raises:
        ValueError: when the module cannot be imported or lacks STAGES / make_source, or a key of STAGES is not
            its spec's name.
    """
    if isinstance(obj, Registry):
        reg = obj
    else:
        name = obj if isinstance(obj, str) else getattr(obj, "__name__", repr(obj))
        if isinstance(obj, str):
            try:
                obj = importlib.import_module(obj)
            except ImportError as e:
                raise ValueError(f"config key 'registry': cannot import module {name!r} ({e})") from e
        stages = getattr(obj, "STAGES", None)
        make_source = getattr(obj, "make_source", None)
        if not isinstance(stages, dict) or not callable(make_source):
            raise ValueError(
                f"registry {name!r} must define STAGES: dict[str, StageSpec] and make_source(dataset, source_cfg)"
            )
        reg = Registry(STAGES=stages, make_source=make_source, name=name)
    for key, spec in reg.STAGES.items():
        if not isinstance(spec, StageSpec) or spec.name != key:
            raise ValueError(f"registry {reg.name!r}: STAGES[{key!r}] must be a StageSpec named {key!r}")
    return reg
