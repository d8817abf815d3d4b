"""Content-addressed cache keys: canonical JSON, raw-input fingerprints and hashes of weight files.

A (dataset, stage) key is the sha256 of the canonical JSON of ``{stage, version, dataset, params, inputs,
hashed_files}``, plus ``code`` (module -> sha256 of its source, see pipeline/code.py) under ``strict_code`` only;
``inputs`` maps each input to the upstream stage's key (Merkle style, so large upstream outputs are never rehashed)
or, for ``raw``, to a fingerprint of the raw files by (relative path, size, mtime_ns). Runtime knobs never enter.

Each unit also gets its own input digest (`unit_digest`: the same ingredients, but only that unit's raw entries and
upstream records), so a stage whose key changed because one sequence changed reuses the other units' outputs.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import hashlib
import json
import logging
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path, PurePath
from typing import Any

from pipeline.store import read_json, sha256_file, write_json_atomic

log = logging.getLogger(__name__)

HASH_CACHE_NAME = ".file_hashes.json"


def to_jsonable(obj: Any) -> Any:
    """Turn a resolved params object into plain JSON types (dataclass -> dict, tuple -> list, Path -> str).

    Raises:
        ValueError: for a value with no JSON form (the message names its type).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ValueError(f"params must have string keys for hashing, got key {k!r} ({type(k).__name__})")
            out[k] = to_jsonable(v)
        return out
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, PurePath):
        return str(obj)
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise ValueError(f"cannot put a {type(obj).__name__} ({obj!r}) into a cache key; use JSON types, Enum or Path")


def canonical_json(obj: Any) -> str:
    """Canonical JSON text: sorted keys, compact separators, ASCII, NaN/inf refused."""
    return json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=True)


def sha256_text(text: str) -> str:
    """Hex sha256 of a string's UTF-8 bytes."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def cache_key(
    stage: str,
    version: int,
    dataset: str,
    params: Any,
    inputs: dict[str, str],
    hashed_files: dict[str, str],
    code: dict[str, str] | None = None,
) -> str:
    """The cache key of one (dataset, stage).

    Args:
        stage: stage name.
        version: stage version (bumped when the meaning of the output changes).
        dataset: dataset name.
        params: resolved Params dataclass instance (or a dict).
        inputs: input name -> upstream key, or raw fingerprint for "raw".
        hashed_files: param name -> sha256 of the file it names (learned weights).
        code: module -> sha256 of its source file (`strict_code`); None leaves the payload exactly as it was
            before code could be keyed, so caches made without `strict_code` keep their keys.

    Returns:
        64 hex digits.
    """
    payload = {
        "stage": stage,
        "version": version,
        "dataset": dataset,
        "params": params,
        "inputs": inputs,
        "hashed_files": hashed_files,
    }
    if code is not None:
        payload["code"] = code
    return sha256_text(canonical_json(payload))


def _upstream_part(rec: Any) -> dict[str, Any]:
    """What of an upstream unit record enters a downstream unit's digest (see `unit_digest`)."""
    if rec.digest is not None:
        return {"digest": rec.digest}
    return {"files": [[f.path, f.bytes, f.sha256] for f in rec.files], "info": rec.info}


def unit_digest(
    *,
    stage: str,
    version: int,
    dataset: str,
    unit: str,
    params: Any,
    hashed_files: dict[str, str],
    code: dict[str, str] | None,
    raw_files: str | None,
    raw_info: dict[str, Any] | None,
    upstream: Mapping[str, Any],
) -> str:
    """The per-unit input digest: sha256 of canonical JSON of everything that decides one unit's output.

    Two units with the same digest have the same output, so a unit of an older key folder of the same (dataset,
    stage) with this digest can be reused instead of recomputed (pipeline/reuse.py). What goes in, exactly:

    - `stage`, `version`, `dataset` and `unit` (run_unit is told the dataset and unit, and may write them);
    - `params` as the key sees them (`masked_params`: paths of hashed files masked) and `hashed_files` (param name
      -> sha256 of the weights file), and `code` (module -> sha256) under `strict_code` only, as in the key;
    - for a stage reading `raw`: `raw_files`, the unit's OWN raw entries (`unit_file_hash`, (relpath, size,
      mtime_ns) of the files `source.files(unit)` lists), and `raw_info`, the source's `fingerprint_info()` (the
      adapter and its resolved options: dataset-wide, so changing it changes every unit's digest);
    - per upstream stage the unit's record there: its own digest, so a unit reruns whenever its upstream unit's
      inputs changed (Merkle style, as keys chain: editing a stage's code under strict_code reruns everything after
      it, even where the upstream bytes came out the same); for an upstream record written before digests existed,
      what the unit reads of it instead: its files (path, bytes, sha256) and its `info` dict.

    Nothing else of the dataset enters: a unit sees only its own raw data and its own upstream units (the engine
    hands `run_unit` nothing else; `pipeline/stage.py` has no way for a stage to read other units). A stage that
    read the whole dataset could not be reused per unit, and would have to be excluded from reuse by the engine.
    Runtime knobs never enter, as for the key.

    Args:
        stage: stage name.
        version: stage version.
        dataset: dataset name.
        unit: unit id.
        params: params as in the key (JSON types).
        hashed_files: param name -> sha256.
        code: module -> sha256 under strict_code, else None (then absent from the payload).
        raw_files: `RawFingerprint.units[unit]`; None for a stage that does not read raw.
        raw_info: `RawFingerprint.info` (None when the source has none or the stage does not read raw).
        upstream: upstream stage name -> that stage's `UnitRecord` of this unit (anything with a `digest`, `files`
            of (path, bytes, sha256) entries and an `info` dict).

    Returns:
        64 hex digits.
    """
    payload: dict[str, Any] = {
        "stage": stage,
        "version": version,
        "dataset": dataset,
        "unit": unit,
        "params": params,
        "hashed_files": hashed_files,
        "raw": None if raw_files is None else {"files": raw_files, "info": raw_info},
        "upstream": {name: _upstream_part(rec) for name, rec in upstream.items()},
    }
    if code is not None:
        payload["code"] = code
    return sha256_text(canonical_json(payload))


def scan_files(root: Path | str) -> list[Path]:
    """Every regular file under `root`, recursively, with os.scandir (fast on 10^4+ files); hidden names skipped.

    Sources can use this to implement `files(unit)`.

    Raises:
        FileNotFoundError: when `root` is not a folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"raw folder {root} does not exist or is not a folder")
    out: list[str] = []
    stack = [str(root)]
    while stack:
        with os.scandir(stack.pop()) as it:
            for e in it:
                if e.name.startswith("."):
                    continue
                if e.is_dir(follow_symlinks=True):
                    stack.append(e.path)
                elif e.is_file(follow_symlinks=True):
                    out.append(e.path)
    out.sort()  # sorting str is ~10x faster than sorting Path
    return [Path(p) for p in out]


def _stat_files(files: Iterable[Path | str]) -> list[tuple[str, int, int]]:
    """(absolute path, size, mtime_ns) of each file, in the given order.

    Raises:
        FileNotFoundError: naming the missing file.
    """
    rows = []
    for p in files:
        sp = os.path.abspath(p)
        try:
            st = os.stat(sp)
        except FileNotFoundError as e:
            raise FileNotFoundError(f"raw file {sp} listed by the source does not exist") from e
        rows.append((sp, st.st_size, st.st_mtime_ns))
    return rows


def _relative_rows(stats: list[tuple[str, int, int]], base: str) -> list[list[Any]]:
    """`stats` as sorted [relative path, size, mtime_ns] rows, paths relative to the absolute folder `base`."""
    prefix = base.rstrip(os.sep) + os.sep
    # plain prefix slicing: os.path.relpath costs as much as the stat itself
    rows = [
        [sp[len(prefix) :] if sp.startswith(prefix) else os.path.relpath(sp, base), size, mtime]
        for sp, size, mtime in stats
    ]
    rows.sort()
    return rows


def _common_folder(abs_paths: Iterable[str]) -> str:
    """The deepest folder holding every path's folder ("." when there are none)."""
    dirs = {os.path.dirname(p) for p in abs_paths}
    return os.path.commonpath(sorted(dirs)) if dirs else "."


def fingerprint_entries(files: Iterable[Path | str], base: Path | str) -> list[list[Any]]:
    """(relative path, size, mtime_ns) of each file, sorted by path.

    Raises:
        FileNotFoundError: naming the missing file.
    """
    return _relative_rows(_stat_files(files), os.path.abspath(base))


def unit_file_hash(stats: list[tuple[str, int, int]]) -> str:
    """sha256 of one unit's own raw entries: canonical JSON of its sorted (relative path, size, mtime_ns) rows.

    Paths are relative to the deepest folder holding all of the unit's files, not to the whole dataset's common
    folder: adding or removing another unit can move that folder (one unit -> two, a unit in another subtree) and
    must not change this unit's hash. Moving the unit's files elsewhere (keeping mtimes) keeps it, as for the key.

    Args:
        stats: (absolute path, size, mtime_ns) of each of the unit's files.
    """
    return sha256_text(canonical_json(_relative_rows(stats, _common_folder(sp for sp, _, _ in stats))))


def unit_raw_hash(source: Any, unit: str) -> str:
    """`unit_file_hash` of one unit's raw files as they are now (stat only): compared with the planned one after the
    unit ran, it tells whether they changed meanwhile.

    Raises:
        FileNotFoundError: naming a file the source lists that does not exist (any more).
    """
    return unit_file_hash(_stat_files(source.files(unit)))


@dataclasses.dataclass(frozen=True)
class RawFingerprint:
    """A raw dataset's fingerprint and its two parts, so a stale reason can tell changed files from files read
    another way (key.json keeps the parts, see `record`)."""

    key: str
    """What enters the cache key as the `raw` input (64 hex digits)."""
    files: str
    """sha256 of the files alone (every unit's (relpath, size, mtime_ns)); equals `key` for a source without
    `fingerprint_info`."""
    info: dict[str, Any] | None
    """The source's `fingerprint_info()` (how the files are read), None when it has none."""
    units: dict[str, str] = dataclasses.field(default_factory=dict)
    """Unit id -> `unit_file_hash` of that unit's own files: the per-unit part of `files`, for the per-unit input
    digest (`unit_digest`); never stored in key.json."""

    def record(self) -> dict[str, Any]:
        """The parts as key.json stores them: {"files": sha256, "info": dict or None}."""
        return {"files": self.files, "info": self.info}


def raw_fingerprint(source: Any, units: Sequence[str]) -> RawFingerprint:
    """Fingerprint of a raw dataset with its parts: every unit's files by (relpath, size, mtime_ns), plus the
    source's `fingerprint_info()` where it has one; the files are listed and stat'ed once.

    Paths are relative to the common folder of all files, so moving the raw data elsewhere (keeping mtimes,
    e.g. `mv` or `cp -p`) keeps the key. A source may also expose `fingerprint_info() -> dict` (JSON types: how
    the files are read, e.g. an adapter and its resolved options); it enters the fingerprint too. Each unit's own
    entries are also hashed alone (`RawFingerprint.units`, see `unit_file_hash`) for the per-unit input digest.

    Args:
        source: object with `files(unit) -> list[Path]`; it must list every file `open(unit)` reads (a file
            shared by several units, such as a calibration file in the dataset root, in each of them), or a change
            of that file would not rerun the unit when units are reused (`unit_digest`).
        units: the unit ids, in any order.
    """
    stats = {u: _stat_files(source.files(u)) for u in units}
    base = _common_folder(sp for rows in stats.values() for sp, _, _ in rows)
    payload: dict[str, Any] = {"units": {u: _relative_rows(rows, base) for u, rows in stats.items()}}
    files = sha256_text(canonical_json(payload))
    per_unit = {u: unit_file_hash(rows) for u, rows in stats.items()}
    extra = getattr(source, "fingerprint_info", None)
    if not callable(extra):
        return RawFingerprint(key=files, files=files, info=None, units=per_unit)
    # The project's DatasetSource gives its adapter and resolved options here (stages/__init__.py), so the same
    # files read another way get another key. Adding that (pre-release) changed every existing cache key of
    # every dataset once; on purpose no stage version was bumped for it.
    info = to_jsonable(extra())
    payload["info"] = info
    return RawFingerprint(key=sha256_text(canonical_json(payload)), files=files, info=info, units=per_unit)


def fingerprint_source(source: Any, units: Sequence[str]) -> str:
    """The cache key's fingerprint of a raw dataset (`raw_fingerprint(source, units).key`, see there).

    Args:
        source: object with `files(unit) -> list[Path]`.
        units: the unit ids, in any order.

    Returns:
        64 hex digits.
    """
    return raw_fingerprint(source, units).key


class FileHashCache:
    """sha256 of large files (weights) remembered by (absolute path, size, mtime_ns) in a small JSON file.

    Args:
        path: the JSON file (normally `<cache_root>/.file_hashes.json`).
        readonly: never write it (dry runs, status).
    """

    def __init__(self, path: Path, readonly: bool = False):
        self.path = Path(path)
        self.readonly = readonly
        self._entries: dict[str, dict[str, Any]] = {}
        self._dirty = False
        if self.path.is_file():
            try:
                data = read_json(self.path)
                self._entries = data if isinstance(data, dict) else {}
            except ValueError:
                log.warning("ignoring corrupt hash cache %s", self.path)

    def sha256(self, file: Path | str) -> str:
        """Hex sha256 of `file`, hashed only when its size or mtime changed since last time."""
        abspath = os.path.abspath(file)
        st = os.stat(abspath)
        hit = self._entries.get(abspath)
        if hit and hit.get("size") == st.st_size and hit.get("mtime_ns") == st.st_mtime_ns:
            return hit["sha256"]
        digest = sha256_file(abspath)
        self._entries[abspath] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest}
        self._dirty = True
        return digest

    def save(self) -> None:
        """Write the cache back if anything was hashed: atomically, merged with entries other processes saved
        meanwhile (two saves at the very same moment can still drop one's new entries: they are rehashed later)."""
        if self._dirty and not self.readonly:
            # merge what other processes saved since we read the file, so concurrent shards keep each other's hashes
            on_disk = {}
            if self.path.is_file():
                try:
                    data = read_json(self.path)
                    on_disk = data if isinstance(data, dict) else {}
                except (ValueError, OSError):
                    pass
            write_json_atomic(self.path, {**on_disk, **self._entries})
            self._dirty = False


HASHED_MARK = "<content in hashed_files>"
"""What a path-holding param becomes in the key: its files' sha256 stand for it, so the path never enters."""


def _path_params(params: Any, prefix: str = "") -> Iterator[tuple[str, str]]:
    """(dotted name, value) of every str / Path field of `params`, nested dataclasses and list items included."""
    if not (dataclasses.is_dataclass(params) and not isinstance(params, type)):
        return
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        name = f"{prefix}{f.name}"
        if isinstance(value, str | PurePath):
            yield name, str(value)
        elif isinstance(value, list | tuple):
            for i, v in enumerate(value):
                if isinstance(v, str | PurePath):
                    yield f"{name}.{i}", str(v)
        else:
            yield from _path_params(value, prefix=f"{name}.")


def _param_holding(params: Any, target: str) -> tuple[str, str] | None:
    """(dotted param name, path of `target` inside it) for the param naming `target` itself (rest "") or, failing
    that, the folder holding it (a model directory); None when no param names it."""
    candidates = [(n, v) for n, v in _path_params(params) if v]
    for name, value in candidates:
        if value == target:
            return name, ""
    abs_target = os.path.abspath(target)
    best: tuple[str, str] | None = None
    for name, value in candidates:
        folder = os.path.abspath(value).rstrip(os.sep)
        # the deepest folder wins: a model directory inside a configured data root names the model's param
        if folder and abs_target.startswith(folder + os.sep) and (best is None or len(folder) > len(best[1])):
            best = (name, folder)
    if best is None:
        return None
    return best[0], abs_target[len(best[1]) + 1 :].replace(os.sep, "/")


def hash_param_files(stage: str, params: Any, files: Iterable[Path | str], cache: FileHashCache) -> dict[str, str]:
    """sha256 of each file a stage declares as keyed (learned weights), by the name of the param that holds it.

    Names are machine independent: the dotted param name (`raft.weights`), the param naming a folder plus the
    file's path inside it (`depth_anything_v2.model/config.json`), or `file:<file name>` for a file no param names.
    Together with `masked_params` this keeps absolute paths out of the key, so a weights folder at another place on
    another machine gives the same key.

    Raises:
        FileNotFoundError: naming the missing file, the param and the stage.
        ValueError: two declared files would get the same name.
    """
    out: dict[str, str] = {}
    for p in files:
        target = str(p)
        held = _param_holding(params, target)
        if held is None:
            name = f"file:{os.path.basename(target)}"
        else:
            name = held[0] if not held[1] else f"{held[0]}/{held[1]}"
        if not os.path.isfile(target):
            param = held[0] if held else name
            raise FileNotFoundError(
                f"stage {stage!r}: file {target} (param {param!r}) does not exist; it enters the cache key, so it "
                f"must be present (set stages.{stage}.params.{param}=<path> or choose another backend)"
            )
        if name in out:
            raise ValueError(f"stage {stage!r}: hashed_files lists two files named {name!r} (last: {target})")
        out[name] = cache.sha256(target)
    return out


def masked_params(params_json: dict[str, Any], hashed_files: dict[str, str]) -> dict[str, Any]:
    """`params_json` with each param that names a hashed file or folder replaced by `HASHED_MARK`.

    The content of those files is in the key through `hashed_files`; their path (absolute, and different on every
    machine or with `ENDO3R_WEIGHTS`) is not a meaning of the output and must not split the cache.
    """
    out = copy.deepcopy(params_json)
    for name in hashed_files:
        if name.startswith("file:"):
            continue
        *parents, leaf = name.split("/", 1)[0].split(".")
        node: Any = out
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node[part]
        if isinstance(node, list):
            node[int(leaf)] = HASHED_MARK
        else:
            node[leaf] = HASHED_MARK
    return out
