"""Config composition for `python -m pipeline`: prepare.yaml + mix + datasets + stages + `key=value` overrides.

Files (all optional except prepare.yaml, the mix and each dataset of the mix)::

    configs/prepare.yaml          registry, cache_root, mix, workers, progress, strict_code
    configs/mixes/<mix>.yaml      datasets: [{name, weight}], params: {stage: {...}} (no other keys: training
                                  reads the mix through `compose` too)
    configs/datasets/<id>.yaml    name, source (opaque, for make_source), stages, params: {stage: {...}}, exclude
    configs/stages/<stage>.yaml   params: (validated by the spec's Params), runtime: (by its Runtime)

Param precedence, lowest first: Params defaults < stage yaml < dataset yaml < mix < command line
(`stages.<stage>.params.<field>=v`). Runtime: Runtime defaults < stage yaml < command line. Every layer is
checked against its dataclass, so a misspelt key fails at once with the list of valid keys and the file it is in,
and a mapping given to a list key (or a list to a mapping key) fails naming the key and the form it takes.

Environment variables: `${oc.env:NAME[,default]}` works everywhere as in omegaconf, and `compose` notes the
variables it read, with the values it found, on its result (`PrepareConfig.env_read`), so a `prepare` can record
them and a later `gc` can compose the same keys again under them (`compose(..., env=...)`).
"""

from __future__ import annotations

import contextvars
import dataclasses
import difflib
import math
import os
import re
import types
import typing
from collections.abc import Collection, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from pipeline.code import module_source
from pipeline.graph import stage_order
from pipeline.stage import Registry, StageSpec, load_registry


def _register_hint(reg: Registry, name: str) -> str:
    """Where a stage the registry lacks gets registered (appended to "unknown stage" messages)."""
    import importlib.util

    try:
        package = importlib.util.find_spec(reg.name)
        module = importlib.util.find_spec(f"{reg.name}.{name}") if package is not None else None
    except (ImportError, ValueError):  # a programmatic registry (no module), or a registry module, not a package
        package = module = None
    where = f"the STAGES dict of {package.origin}" if package is not None and package.origin else "the STAGES dict"
    if module is not None:
        return f"module {reg.name}.{name} exists but is not registered: add its SPEC to {where}"
    return f"if {name!r} is a new stage (not a misspelt one), add its module's SPEC to {where} (registry {reg.name!r})"


@dataclass
class PrepareFile:
    """Schema of configs/prepare.yaml (runtime settings that never enter a key, except `strict_code`)."""

    registry: str = "stages"
    """Python module exposing STAGES and make_source."""
    cache_root: str = "cache"
    """Where outputs go (relative paths are relative to the working directory)."""
    mix: str = "synthetic"
    """configs/mixes/<mix>.yaml picks the datasets to prepare."""
    workers: int = 1
    """Processes per stage; 1 runs units in this process."""
    progress: bool = True
    """Show progress bars: per stage over its units and inside units (pipeline/progress.py: a terminal gets tqdm's
    bars, a log plain lines)."""
    strict_code: bool = False
    """Key each stage also by the sha256 of its code modules' source files (its module + StageSpec.code)."""


@dataclass
class DatasetFile:
    """Schema of configs/datasets/<id>.yaml."""

    name: str = ""
    """Dataset id; must equal the file name."""
    source: dict[str, Any] = field(default_factory=dict)
    """Opaque to the engine; handed to make_source."""
    stages: list[str] = field(default_factory=list)
    """Stages this dataset needs; order comes from their inputs."""
    params: dict[str, Any] = field(default_factory=dict)
    """Per-dataset stage-param overrides: {stage: {field: value}}."""
    exclude: list[str] = field(default_factory=list)
    """Unit ids the source lists that every stage leaves out (broken sequences); empty: none."""


@dataclass
class StageFile:
    """Schema of configs/stages/<stage>.yaml."""

    params: dict[str, Any] = field(default_factory=dict)
    """Defaults of the stage's keyed Params."""
    runtime: dict[str, Any] = field(default_factory=dict)
    """Defaults of the stage's Runtime knobs."""


@dataclass
class DatasetConfig:
    """One dataset, fully resolved."""

    name: str
    """Dataset id."""
    weight: float
    """Its weight in the mix (unused by the engine)."""
    source: dict[str, Any]
    """Resolved `source:` mapping for make_source."""
    stages: list[str]
    """Its stages in topological order."""
    params: dict[str, Any]
    """Stage name -> resolved Params instance."""
    exclude: list[str] = field(default_factory=list)
    """Unit ids left out before planning (`exclude:` of its yaml or `datasets.<id>.exclude=[...]`), sorted."""


@dataclass
class PrepareConfig:
    """Everything `prepare` and `status` need."""

    registry: Registry
    """Stages and the source factory."""
    cache_root: Path
    """Absolute cache root."""
    mix: str
    """Mix name."""
    workers: int
    """Processes per stage."""
    progress: bool
    """Show progress bars."""
    datasets: dict[str, DatasetConfig]
    """Dataset name -> config, in mix order."""
    runtime: dict[str, Any]
    """Stage name -> resolved Runtime instance."""
    configs_dir: Path
    """The configs folder composed from."""
    strict_code: bool = False
    """Keys also hold the sha256 of each stage's code modules (see pipeline/code.py)."""
    env_read: dict[str, str | None] = field(default_factory=dict)
    """Name -> value (None: unset) of every environment variable this composition's `${oc.env:...}` read, sorted."""


# --- environment reads -------------------------------------------------------------------------------------------
# omegaconf keeps one resolver table per process, so replacing `oc.env` to watch reads would change it for every
# other user of omegaconf here and mix up the reads of separate compositions. Instead, while composing, each
# `${oc.env:` is renamed to a resolver name only this module uses, and that resolver notes its reads in the
# collector of the composition running in this context (a ContextVar: nested or concurrent composes each get their
# own). Renaming, rather than scanning the interpolation strings, records exactly the reads that happened (a
# variable named by another interpolation, a default that is itself `${oc.env:...}`) with the value they found.
_ENV_RESOLVER = "_pipeline_env"
_OC_ENV = re.compile(r"(?<!\\)((?:\\\\)*)\$\{(\s*)oc\.env(\s*):")
"""`${oc.env:` (spaces allowed as omegaconf allows them) not escaped by an odd number of backslashes."""


@dataclass
class _EnvScope:
    """The environment one `compose` reads through."""

    given: Mapping[str, str | None]
    """Values that replace the process environment's (None: unset), e.g. a recorded invocation's."""
    reads: dict[str, str | None] = field(default_factory=dict)
    """What was read so far: name -> value found (None: unset)."""


_env_scope: contextvars.ContextVar[_EnvScope | None] = contextvars.ContextVar("pipeline_env_scope", default=None)


def _read_env(key: str, *default: Any) -> Any:
    """`oc.env` as omegaconf defines it (value, else the default as a string, None kept; else KeyError), reading
    the running composition's given values first and noting what it found."""
    scope = _env_scope.get()
    if scope is not None and key in scope.given:
        value = scope.given[key]
    else:
        value = os.environ.get(key)
    if scope is not None:
        scope.reads[key] = value
    if value is not None:
        return value
    if not default:
        raise KeyError(f"Environment variable '{key}' not found")
    d = default[0]
    return d if d is None or isinstance(d, str) else str(d)


def _ensure_env_resolver() -> None:
    """Register the noting resolver under its private name if it is not (before every use that needs it)."""
    # On use, not at import, and again after someone's OmegaConf.clear_resolvers(); replace=True only ever
    # replaces this same function (two threads registering at once).
    if not OmegaConf.has_resolver(_ENV_RESOLVER):
        OmegaConf.register_resolver(_ENV_RESOLVER, _read_env, replace=True, annotation_validation="off")


@contextmanager
def _reading_env(given: Mapping[str, str | None] | None) -> Iterator[_EnvScope]:
    """The block's `${oc.env:...}` reads (through `_env_targets`) go to a fresh scope, which it yields."""
    scope = _EnvScope(given=dict(given or {}))
    token = _env_scope.set(scope)
    try:
        yield scope
    finally:
        _env_scope.reset(token)


def _env_targets(obj: Any) -> Any:
    """A plain container (dicts, lists, strings) with every `${oc.env:` pointed at the noting resolver."""
    if isinstance(obj, str):
        return _OC_ENV.sub(lambda m: f"{m.group(1)}${{{m.group(2)}{_ENV_RESOLVER}{m.group(3)}:", obj)
    if isinstance(obj, Mapping):
        return {k: _env_targets(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_env_targets(v) for v in obj]
    return obj


_INTERP_OPEN = re.compile(r"(\\*)\$\{")
"""`${` with the backslashes before it: what omegaconf's grammar reads as an interpolation or its escape."""


def _literal(obj: Any) -> Any:
    """A plain container whose strings omegaconf gives back unchanged: every `${` escaped (n backslashes before
    it become 2n + 1, which omegaconf reads as n backslashes and a literal `${`)."""
    if isinstance(obj, str):
        return _INTERP_OPEN.sub(lambda m: "\\" * (2 * len(m.group(1)) + 1) + "${", obj)
    if isinstance(obj, Mapping):
        return {k: _literal(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_literal(v) for v in obj]
    return obj


def _env_changes(obj: Any) -> Any:
    """Only the parts of a plain container that `_env_targets` changes (None: nothing), to merge onto a typed
    config without touching its other nodes; a list with a changed item comes whole (merging replaces lists)."""
    new = _env_targets(obj)
    if new == obj:
        return None
    if isinstance(obj, Mapping):
        return {k: c for k, v in obj.items() if (c := _env_changes(v)) is not None}
    return new


def _resolved(cfg: Any) -> Any:
    """`OmegaConf.to_container(cfg, resolve=True)` with the environment read through the noting resolver."""
    _ensure_env_resolver()
    raw = OmegaConf.to_container(cfg, resolve=False)
    return OmegaConf.to_container(OmegaConf.create(_env_targets(raw)), resolve=True)


def _dataclass_fields(schema: type) -> dict[str, Any]:
    try:
        hints = typing.get_type_hints(schema)
    except Exception:  # noqa: BLE001 - annotations naming TYPE_CHECKING-only types: no nested checks then
        hints = {}
    return {f.name: hints.get(f.name) for f in dataclasses.fields(schema)}


def did_you_mean(name: str, known: Iterable[str]) -> str:
    """` (did you mean 'x'?)` for the name of `known` closest to the misspelt `name`, else "": the one suggestion
    every command prints for an unknown command, key, mix or dataset, right after the name it is refusing."""
    close = difflib.get_close_matches(str(name), list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _container(hint: Any) -> tuple[str, Any] | None:
    """('list' or 'mapping', the annotation) when a field's annotation (or a member of its `X | None` union) is that
    container (a dataclass counts as a mapping), else None."""
    members = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    for t in members:
        base = typing.get_origin(t) or t
        if base in (list, tuple):
            return "list", t
        if base is dict or (isinstance(base, type) and (issubclass(base, Mapping) or dataclasses.is_dataclass(base))):
            return "mapping", t
    return None


def _entries(value: Any, path: str = "") -> list[tuple[str, Any]]:
    """(dotted key, scalar) for each value at the bottom of nested mappings, in order."""
    if isinstance(value, Mapping):
        return [e for k, v in value.items() for e in _entries(v, f"{path}.{k}" if path else str(k))]
    return [(path, value)]


def _list_items(value: Mapping[str, Any], hint: Any, key_value_lists: bool, yaml_files: bool) -> str:
    """The items of the list to suggest for a list key that was given the mapping `value` (`check_keys`)."""
    entries = _entries(value)
    if key_value_lists:
        if typing.get_args(hint) == (str,):
            # `{enc_depth:1}` without a space is YAML for the key "enc_depth:1" with no value
            return ",".join(f"{k}={v}" if v is not None else k.replace(":", "=", 1) for k, v in entries)
        return "<value>,<value>"
    if typing.get_args(hint) == (str,):
        # every such list holds names (stages, unit ids, export formats): a string is the item; `stages: {rectify: 1}`
        # or `export={colmap}` names it by its key (a flag-like value, or none); under a deeper key it is anyone's
        # guess. A list of numbers has no names to offer, so there the values are the items.
        items = [leaf if isinstance(leaf, str) else None if "." in k else k for k, leaf in entries]
    else:
        items = [leaf for _, leaf in entries]
    sep = ", " if yaml_files else ","  # on a command line alone, the list is one shell word
    return sep.join(map(str, items)) if items and None not in items else sep.join(["<value>", "<value>"])


def _check_container(
    key: str, name: str, value: Any, hint: Any, where: str, key_value_lists: bool, yaml_files: bool
) -> None:
    """Refuse a mapping for a list key and a list for a mapping key: omegaconf's merge would fail on either with a
    bare "Cannot merge incompatible container types" TypeError that names neither the key nor the layer.

    Args:
        key: the dotted key within the layer (`optim.betas`), as the command line writes it.
        name: its last part, as a YAML mapping writes it (`betas`).
        yaml_files: the form in a YAML file is shown too (`check_keys`).

    Raises:
        ValueError: naming `where`, the key and the form it takes (built from the value given where it can be).
    """
    kind, annotation = _container(hint) or (None, None)
    if kind == "list" and isinstance(value, Mapping):
        shown = _list_items(value, annotation, key_value_lists, yaml_files)
        in_yaml = f" (in a YAML file: `{name}: [{shown}]`)" if yaml_files else ""
        raise ValueError(
            f"{where}: config key {key} is a list, got a mapping ({key}.<name>=... or {key}={{...}}); give it as "
            f"{key}=[{shown}]{in_yaml}"
        )
    if kind == "mapping" and isinstance(value, list | tuple):
        names = f"; valid names: {sorted(_dataclass_fields(hint))}" if dataclasses.is_dataclass(hint) else ""
        in_yaml = f" (in a YAML file: `{name}: {{<name>: <value>}}`)" if yaml_files else ""
        raise ValueError(
            f"{where}: config key {key} is a mapping, got a list ([{', '.join(map(str, value))}]); give it as "
            f"{key}.<name>=<value>{in_yaml}{names}"
        )


def check_keys(
    data: Mapping[str, Any], schema: type, where: str, *, key_value_lists: bool = False, yaml_files: bool = True
) -> None:
    """Refuse keys `schema` (a dataclass, nested ones included) does not have, listing the valid ones, a mapping
    given to one of its list keys and a list given to a mapping key.

    Args:
        data: one layer (a file's mapping, the command line's overrides).
        where: the layer, first in each message.
        key_value_lists: the schema's `list[str]` keys hold `key=value` strings (the training config's
            `model_overrides`, `data.prepare_overrides`): a mapping given to one is suggested as its `k=v`
            entries, and every suggested list is one shell word (no spaces; `<value>,<value>` for other lists).
            Otherwise a `list[str]` key holds names: a mapping given to it is suggested as its string values or,
            where it holds none, its keys (`stages: {rectify: 1}`: `stages=[rectify]`); a mapping for any other
            list key (numbers) is suggested as its values.
        yaml_files: the keys can be written in a YAML file too, whose form a message shows beside the command
            line's; False for a command's key=value options, which no file holds (`endo3r.options.parse_options`):
            the command-line form alone and every suggested list one shell word.

    Raises:
        ValueError: naming `where`, the bad key and the valid keys (an unknown key: `where.<parent key>`; a
            container of the wrong kind: the dotted key from the layer's top and the form it takes).
    """
    _check_layer(data, schema, where, "", key_value_lists, yaml_files)


def _check_layer(
    data: Mapping[str, Any], schema: type, where: str, path: str, key_value_lists: bool, yaml_files: bool
) -> None:
    """`check_keys` for the part of a layer at dotted key `path` ("" for its top), whose schema is `schema`."""
    valid = _dataclass_fields(schema)
    for k, v in data.items():
        if k not in valid:  # in the loop: the first bad key met is reported, whatever is wrong with it
            raise _unknown_key_error(k, valid, f"{where}.{path}" if path else where)
        key, sub = f"{path}.{k}" if path else str(k), valid[k]
        _check_container(key, str(k), v, sub, where, key_value_lists, yaml_files)
        if isinstance(sub, type) and dataclasses.is_dataclass(sub) and isinstance(v, Mapping):
            _check_layer(v, sub, where, key, key_value_lists, yaml_files)


def config_error_line(err: OmegaConfBaseException, given: Mapping[str, Any] | None = None) -> str:
    """One line for an omegaconf error: the key, the value given there and what the schema expects.

    omegaconf's own text runs over several lines (full_key, reference_type, object_type); a user needs the key, the
    value and the expected kind, on the line that starts with the command's name.

    Args:
        err: the error omegaconf raised while merging `given` onto a schema (or converting it).
        given: the nested mapping that was merged (a layer, the command line), to show the value at fault.
    """
    first = str(getattr(err, "msg", None) or err).strip().splitlines()
    why = first[0] if first else type(err).__name__
    key = getattr(err, "full_key", None)
    if not key:
        return why
    node: Any = given
    found = given is not None
    for part in str(key).split("."):
        if isinstance(node, Mapping) and part in node:
            node = node[part]
        else:
            found = False
            break
    if not found:
        return f"config key {key!r}: {why}"
    if isinstance(node, Mapping):
        return f"config key {key!r} holds one value, not a group: set {key}=<value>, not {key}.<name>=... ({why})"
    if node is None:
        return f"config key {key!r} is empty or null; expected a value ({why})"
    shown = "[" + ", ".join(map(str, node)) + "]" if isinstance(node, list | tuple) else str(node)
    if isinstance(node, list | tuple):
        return f"config key {key}={shown}: a list where one value is expected ({why})"
    if "ListConfig" in why or "list" in why.split(":")[0].lower():
        return f"config key {key}={shown}: expected a list, e.g. {key}=[{shown}] ({why})"
    return f"config key {key}={shown}: {why}"


def build_typed(schema: type, layers: list[tuple[str, Mapping[str, Any]]]) -> Any:
    """Merge layers (lowest precedence first) onto `schema`'s defaults; return a validated instance.

    Args:
        schema: a dataclass type.
        layers: (where, mapping) pairs of plain, already resolved values (`_load_yaml`, `parse_overrides`, an
            earlier `build_typed`'s fields); `where` names the file or flag in error messages. Their strings are
            kept as given, `${...}` included; only the schema's own defaults are resolved here.

    Raises:
        ValueError: unknown key, wrong type or a missing mandatory value, naming the layer.
    """
    _ensure_env_resolver()  # also called outside `compose` (then its reads are nobody's)
    cfg = OmegaConf.structured(schema)
    defaults = _env_changes(OmegaConf.to_container(cfg, resolve=False))  # a default like "${oc.env:W,w}/model"
    if defaults:
        cfg = OmegaConf.merge(cfg, defaults)
    for where, layer in layers:
        if not layer:
            continue
        check_keys(layer, schema, where)
        try:
            # layers come resolved: a `${` left in one was escaped in its file (or came from a variable's value), so
            # it is escaped again, else the merge would make it an interpolation and resolve it a second time
            cfg = OmegaConf.merge(cfg, _literal(layer))
        except OmegaConfBaseException as e:
            raise ValueError(f"{where}: {type(e).__name__}: {config_error_line(e, layer)}") from e
    try:
        return OmegaConf.to_object(cfg)
    except OmegaConfBaseException as e:
        raise ValueError(f"{schema.__name__}: {type(e).__name__}: {config_error_line(e)}") from e


def _load_yaml(path: Path, what: str, options_dir: Path | None = None) -> dict[str, Any]:
    if not path.is_file():
        hint = ""
        if options_dir is not None and options_dir.is_dir():
            names = sorted(p.stem for p in options_dir.glob("*.yaml"))
            hint = did_you_mean(path.stem, names) + f"; available: {names}"
        raise ValueError(f"{what}: {path} does not exist{hint}")
    try:
        data = _resolved(OmegaConf.load(path))
    except OmegaConfBaseException as e:
        raise ValueError(f"{path}: {getattr(e, 'msg', e)}") from e
    except Exception as e:  # yaml.YAMLError and friends
        raise ValueError(f"{path}: not valid YAML ({e})") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def parse_overrides(
    overrides: list[str], where: str = "command line", resolve: bool = True, hint: str = "e.g. mix=synthetic"
) -> dict[str, Any]:
    """`key=value` strings (dotted keys, YAML values) as one nested dict, as `OmegaConf.from_dotlist` reads them.

    Args:
        overrides: the strings, e.g. ["mix=synthetic", "stages.rectify.params.width=320"].
        where: who gave them, for the messages ("command line", a command's name).
        resolve: resolve `${...}` interpolations.
        hint: what the not-key=value message adds in brackets (an example, or where the valid keys are listed).

    Raises:
        ValueError: a string that is not key=value, or whose value is not valid YAML (naming that override and how
            to quote it; YAML reads a leading `*` as an alias, so a glob like `**/*.npz` needs quotes).
    """
    for o in overrides:
        if "=" not in o or o.startswith("="):
            raise ValueError(f"{where}: override {o!r} must look like key=value ({hint})")
    try:
        parsed = OmegaConf.from_dotlist(list(overrides))
        return (_resolved(parsed) if resolve else OmegaConf.to_container(parsed, resolve=False)) or {}
    except (OmegaConfBaseException, yaml.YAMLError) as e:
        for o in overrides:  # name the override at fault, not the whole list
            try:
                OmegaConf.from_dotlist([o])
            except (OmegaConfBaseException, yaml.YAMLError) as one:
                key, value = o.split("=", 1)
                why = str(getattr(one, "msg", None) or one).strip().splitlines()[0]
                raise ValueError(
                    f"{where}: override {o!r}: the value is not valid YAML ({why}); quote it, e.g. {key}='\"{value}\"'"
                ) from e
        raise ValueError(f"{where}: cannot parse overrides {overrides}: {getattr(e, 'msg', e)}") from e


def _as_mapping(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(value).__name__} ({value!r})")
    return dict(value)


_MIX_KEYS = ("datasets", "params")
"""The keys of a mix file; nothing else reads one (training goes through `compose`, `endo3r.data.check` and the
evaluation through `read_mix`), so any other key is a misspelling."""
_MIX_ENTRY_KEYS = ("name", "weight")
"""The keys of one `datasets:` entry of a mix file."""


def _unknown_key_error(key: str, valid: Collection[str], where: str) -> ValueError:
    """The error for `key`, not in `valid`, naming `where`, the closest valid key and all of them: the one wording of
    an unknown key (config layers, the command line's top level, mix files)."""
    return ValueError(f"{where}: unknown key {key!r}{did_you_mean(key, valid)}; valid keys: {sorted(valid)}")


def _unknown_key(data: Mapping[str, Any], valid: Collection[str], where: str) -> None:
    """Refuse the first key of `data` not in `valid` (`_unknown_key_error`)."""
    for k in data:
        if k not in valid:
            raise _unknown_key_error(k, valid, where)


def _mix_weight(value: Any, where: str) -> float:
    """A mix entry's weight as a float. A numeric string passes (an `${oc.env:...}` value is one); a negative weight
    is refused, not read as 0 the way training would skip it, and so is a boolean (YAML's `yes`)."""
    try:
        weight = float(value) if not isinstance(value, bool) else None
    except (TypeError, ValueError):
        weight = None
    if weight is None or not math.isfinite(weight) or weight < 0:
        raise ValueError(
            f"{where}: expected a finite number >= 0 (0 leaves the dataset out of training), got {value!r}"
        )
    return weight


def read_mix(configs_dir: Path, mix: str) -> tuple[list[tuple[str, float]], dict[str, Any]]:
    """(name, weight) of each dataset of configs/mixes/<mix>.yaml, in order, and its `params` mapping.

    Raises:
        ValueError: naming the file and the key: no such mix (listing the known ones), a key other than `_MIX_KEYS`
            at the top or `_MIX_ENTRY_KEYS` in an entry (with the closest valid one), an empty `datasets` list, an
            entry without a string name, a weight that is not a finite number >= 0 (default 1.0), a dataset listed
            twice.
    """
    path = configs_dir / "mixes" / f"{mix}.yaml"
    data = _load_yaml(path, f"config key 'mix={mix}'", configs_dir / "mixes")
    _unknown_key(data, _MIX_KEYS, str(path))
    entries = data.get("datasets")
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: 'datasets' must be a non-empty list of {{name, weight}}")
    out = []
    for i, e in enumerate(entries):
        if isinstance(e, Mapping):
            _unknown_key(e, _MIX_ENTRY_KEYS, f"{path}: datasets[{i}]")
        if not isinstance(e, Mapping) or not isinstance(e.get("name"), str):
            raise ValueError(f"{path}: datasets[{i}] must be a mapping with a string 'name', got {e!r}")
        out.append((e["name"], _mix_weight(e.get("weight", 1.0), f"{path}: datasets[{i}].weight ({e['name']})")))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: a dataset is listed twice in {names}")
    return out, _as_mapping(data.get("params"), f"{path}: params")


def compose(
    configs_dir: Path | str,
    overrides: list[str] | None = None,
    registry: Any = None,
    env: Mapping[str, str | None] | None = None,
    where: str = "command line",
) -> PrepareConfig:
    """Compose the prepare configuration.

    The process environment is neither read outside `${oc.env:...}` nor changed; the variables those read are on
    the result (`env_read`).

    Args:
        configs_dir: the configs folder (holding prepare.yaml).
        overrides: `key=value` strings: `mix=synthetic`, `workers=2`, `stages.<s>.params.<f>=v`,
            `stages.<s>.runtime.<f>=v`, `datasets.<d>.source.root=/x`, `datasets.<d>.exclude=[u1,u2]`.
        registry: a Registry / module / module name; default: the `registry` config key, imported.
        env: environment variables `${oc.env:...}` reads instead of the process's (value None: unset), e.g. those a
            recorded invocation read; variables not named here come from the process environment.
        where: who gave `overrides`, for the messages (e.g. a training config's `data.prepare_overrides`).

    Raises:
        ValueError: any config problem, naming the file or override and, for keys, the valid ones.
    """
    with _reading_env(env) as scope:
        cfg = _compose(Path(configs_dir), overrides, registry, where)
    return dataclasses.replace(cfg, env_read=dict(sorted(scope.reads.items())))


def _compose(configs_dir: Path, overrides: list[str] | None, registry: Any, where: str) -> PrepareConfig:
    """`compose` without the environment scope."""
    cli = parse_overrides(list(overrides or []), where)
    cli_stages = _as_mapping(cli.pop("stages", None), f"{where}: stages")
    cli_datasets = _as_mapping(cli.pop("datasets", None), f"{where}: datasets")
    top_valid = sorted([f.name for f in dataclasses.fields(PrepareFile)] + ["stages", "datasets"])
    _unknown_key(cli, top_valid, where)
    prepare_path = configs_dir / "prepare.yaml"
    prep: PrepareFile = build_typed(
        PrepareFile, [(str(prepare_path), _load_yaml(prepare_path, "configs")), (where, cli)]
    )
    reg = load_registry(registry if registry is not None else prep.registry)
    if prep.workers < 1:
        raise ValueError(f"config key 'workers' must be >= 1, got {prep.workers}")

    mix_entries, mix_params = read_mix(configs_dir, prep.mix)
    mix_path = configs_dir / "mixes" / f"{prep.mix}.yaml"
    for s in mix_params:
        if s not in reg.STAGES:
            raise ValueError(
                f"{mix_path}: params: unknown stage {s!r}; valid stages: {sorted(reg.STAGES)}; {_register_hint(reg, s)}"
            )
    for s, v in cli_stages.items():
        if s not in reg.STAGES:
            raise ValueError(
                f"{where}: stages.{s}: unknown stage; valid stages: {sorted(reg.STAGES)}; {_register_hint(reg, s)}"
            )
        check_keys(_as_mapping(v, f"{where}: stages.{s}"), StageFile, f"{where}: stages.{s}")
    mix_names = [n for n, _ in mix_entries]
    for d in cli_datasets:
        if d not in mix_names:
            raise ValueError(f"{where}: datasets.{d}: not in mix {prep.mix!r}; its datasets: {mix_names}")

    stage_files: dict[str, StageFile] = {}

    def stage_file(name: str) -> StageFile:
        if name not in stage_files:
            path = configs_dir / "stages" / f"{name}.yaml"
            data = _load_yaml(path, "stage config") if path.is_file() else {}
            stage_files[name] = build_typed(StageFile, [(str(path), data)])
        return stage_files[name]

    datasets: dict[str, DatasetConfig] = {}
    used: set[str] = set()
    for name, weight in mix_entries:
        path = configs_dir / "datasets" / f"{name}.yaml"
        data = _load_yaml(path, f"mix {prep.mix!r} dataset {name!r}", configs_dir / "datasets")
        ds: DatasetFile = build_typed(
            DatasetFile,
            [(str(path), data), (f"{where}: datasets.{name}", _as_mapping(cli_datasets.get(name), ""))],
        )
        if ds.name != name:
            raise ValueError(f"{path}: name is {ds.name!r}, expected {name!r} (the file name)")
        for s in ds.stages:
            if s not in reg.STAGES:  # before stage_order, whose generic message cannot say where stages register
                raise ValueError(
                    f"{path}: stages: unknown stage {s!r}; valid stages: {sorted(reg.STAGES)}; {_register_hint(reg, s)}"
                )
        order = stage_order(name, ds.stages, reg.STAGES, f"{path}: stages")
        for s in ds.params:
            if s not in order:
                raise ValueError(f"{path}: params: unknown stage {s!r}; this dataset's stages: {order}")
        params = {}
        for s in order:
            spec: StageSpec = reg.STAGES[s]
            cli_s = _as_mapping(cli_stages.get(s), "")
            params[s] = build_typed(
                spec.Params,
                [
                    (f"{configs_dir / 'stages' / s}.yaml: params", stage_file(s).params),
                    (f"{path}: params.{s}", _as_mapping(ds.params.get(s), f"{path}: params.{s}")),
                    (f"{mix_path}: params.{s}", _as_mapping(mix_params.get(s), f"{mix_path}: params.{s}")),
                    (f"{where}: stages.{s}.params", _as_mapping(cli_s.get("params"), "")),
                ],
            )
            used.add(s)
        datasets[name] = DatasetConfig(
            name=name,
            weight=weight,
            source=ds.source,
            stages=order,
            params=params,
            exclude=_exclude_list(ds.exclude, path, name),
        )

    if prep.strict_code:
        for s in sorted(used):  # a module that cannot be found fails here, before any dataset is listed
            for module in reg.STAGES[s].code_modules:
                module_source(module, s)

    runtime = {}
    for s in sorted(used | set(cli_stages)):
        cli_s = _as_mapping(cli_stages.get(s), "")
        runtime[s] = build_typed(
            reg.STAGES[s].Runtime,
            [
                (f"{configs_dir / 'stages' / s}.yaml: runtime", stage_file(s).runtime),
                (f"{where}: stages.{s}.runtime", _as_mapping(cli_s.get("runtime"), "")),
            ],
        )
    return PrepareConfig(
        registry=reg,
        cache_root=Path(prep.cache_root).expanduser().resolve(),
        mix=prep.mix,
        workers=prep.workers,
        progress=prep.progress,
        datasets=datasets,
        runtime=runtime,
        configs_dir=configs_dir,
        strict_code=prep.strict_code,
    )


def _exclude_list(exclude: list[str], path: Path, name: str) -> list[str]:
    """The dataset's `exclude:` ids, sorted and once each (whether they are units is checked when planning).

    Raises:
        ValueError: an empty id, naming the yaml key and the override.
    """
    for u in exclude:
        if not u or u.strip() != u:
            raise ValueError(
                f"{path}: exclude: {u!r} is not a unit id (empty or with surrounding blanks); also settable as "
                f"datasets.{name}.exclude=[...] on the command line"
            )
    return sorted(set(exclude))


def select_datasets(cfg: PrepareConfig, names: list[str]) -> PrepareConfig:
    """`cfg` restricted to some of its mix's datasets (keys are unchanged: the mix's params still apply).

    Raises:
        ValueError: a name the mix does not list (naming the valid ones).
    """
    unknown = [n for n in names if n not in cfg.datasets]
    if unknown:
        raise ValueError(
            f"--datasets {','.join(names)}: {unknown} not in mix {cfg.mix!r}; its datasets: {list(cfg.datasets)}"
        )
    return dataclasses.replace(cfg, datasets={n: d for n, d in cfg.datasets.items() if n in names})
