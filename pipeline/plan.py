"""Resolve one dataset into per-stage cache keys and folders (shared by `prepare` and `status`)."""

from __future__ import annotations

import difflib
import logging
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.code import code_hashes
from pipeline.config import DatasetConfig, PrepareConfig
from pipeline.keys import (
    FileHashCache,
    cache_key,
    hash_param_files,
    masked_params,
    raw_fingerprint,
    to_jsonable,
    unit_digest,
)
from pipeline.manifest import UnitRecord, check_unit_files, manifest_records
from pipeline.stage import RAW, StageSpec
from pipeline.store import MANIFEST_NAME, StageDirs, check_unit_id, first_few, read_json, stage_dirs

log = logging.getLogger(__name__)


@dataclass
class StagePlan:
    """One (dataset, stage) with its key and folders."""

    dataset: str
    """Dataset name."""
    spec: StageSpec
    """The stage."""
    params: Any
    """Resolved Params instance."""
    params_json: dict
    """Params as plain JSON, paths as configured here."""
    inputs: dict[str, str]
    """Input name -> upstream key or raw fingerprint."""
    hashed_files: dict[str, str]
    """Param name -> sha256 of the file it names."""
    key: str
    """Full cache key."""
    dirs: StageDirs
    """Its cache folders."""
    code: dict[str, str] | None = None
    """Module -> sha256 of its source file under `strict_code`; None when code is not keyed."""
    key_params: dict | None = None
    """Params as they enter the key, key.json and the manifest: paths of hashed files masked (see
    `keys.masked_params`); None means the same as `params_json`."""
    raw_source: dict | None = None
    """For a stage reading `raw`: the parts of its raw fingerprint, {"files": sha256 of the files alone, "info": the
    source's fingerprint_info or None} (`keys.RawFingerprint.record`), so a stale reason can say which changed."""
    raw_units: dict[str, str] | None = None
    """For a stage reading `raw`: unit id -> hash of that unit's own raw files (`keys.RawFingerprint.units`), for
    the per-unit input digest; None otherwise."""

    @property
    def upstream(self) -> list[str]:
        """The stages this plan reads (required and present optional ones)."""
        return [i for i in self.inputs if i != RAW]

    @property
    def label(self) -> str:
        """`stage[dataset]`, as messages name it."""
        return f"{self.spec.name}[{self.dataset}]"

    def unit_digest(self, unit: str, upstream: Mapping[str, UnitRecord]) -> str:
        """The unit's input digest (`keys.unit_digest`) under this plan.

        Args:
            unit: unit id.
            upstream: each upstream stage of the plan -> its record of this unit.

        Raises:
            ValueError: an upstream stage of the plan is missing from `upstream`, or the unit has no raw entries.
        """
        missing = [s for s in self.upstream if s not in upstream]
        if missing:
            raise ValueError(f"{self.label}: unit {unit!r}: no record of upstream {', '.join(missing)} to digest")
        reads_raw = RAW in self.inputs
        if reads_raw and (self.raw_units is None or unit not in self.raw_units):
            raise ValueError(f"{self.label}: unit {unit!r} has no raw fingerprint entries")
        return unit_digest(
            stage=self.spec.name,
            version=self.spec.version,
            dataset=self.dataset,
            unit=unit,
            params=self.params_json if self.key_params is None else self.key_params,
            hashed_files=self.hashed_files,
            code=self.code,
            raw_files=self.raw_units[unit] if reads_raw else None,
            raw_info=self.raw_source["info"] if reads_raw and self.raw_source is not None else None,
            upstream={s: upstream[s] for s in self.upstream},
        )

    def key_info(self) -> dict[str, Any]:
        """What went into the key (stored as key.json in the stage folder)."""
        info = {
            "stage": self.spec.name,
            "version": self.spec.version,
            "dataset": self.dataset,
            "key": self.key,
            "params": self.params_json if self.key_params is None else self.key_params,
            "inputs": self.inputs,
            "hashed_files": self.hashed_files,
        }
        if self.code is not None:  # absent without strict_code, so key.json stays as it always was
            info["code"] = self.code
        if self.raw_source is not None:  # not part of the key's payload: `inputs.raw` already hashes both parts
            info["raw_source"] = self.raw_source
        return info


@dataclass
class PendingRaw:
    """Raw data a source's `materialize()` has still to make (what its optional `to_materialize()` returns)."""

    action: str
    """Past participle of what is done to it, for messages ("rendered", "downloaded")."""
    description: str
    """What will be made and where, e.g. "2 sequences x 48 frames (320x256) into data/raw/synthetic"."""
    units: list[str] | None = None
    """The unit ids the source will list once it is made; None when they cannot be known before."""
    problem: str = ""
    """What is missing now, for errors of commands that need the data (naming the folder); empty = "raw data not
    <action> yet (<description>)"."""

    def sentence(self) -> str:
        """One line for messages: `the raw data will be rendered first: <description>`."""
        return f"the raw data will be {self.action} first: {self.description}"


class RawNotReady(FileNotFoundError):
    """A source's raw data has not been made yet (only `prepare` makes it); planning without making it stops here.

    A FileNotFoundError, as an absent raw folder always was, so callers that report missing raw data keep doing so.
    """

    def __init__(self, dataset: str, pending: PendingRaw):
        what = (
            pending.problem or f"raw data not {pending.action} yet ({pending.description}); `prepare` does that first"
        )
        super().__init__(f"dataset {dataset!r}: {what}")
        self.dataset = dataset
        """The dataset's name."""
        self.pending = pending
        """What is still to be made."""


@dataclass
class DatasetPlan:
    """A dataset's source, units and stage plans."""

    config: DatasetConfig
    """Its resolved config."""
    source: Any
    """The Source from make_source."""
    units: list[str]
    """Sorted unit ids (every stage of a dataset processes the same units)."""
    stages: dict[str, StagePlan]
    """Stage name -> plan, in topological order."""
    excluded: list[str] = field(default_factory=list)
    """Unit ids the source lists that the config's `exclude` left out (sorted); not in `units`."""


def exclude_where(cfg: PrepareConfig, dataset: str) -> str:
    """How a user sets a dataset's exclusions: its yaml's key and the command-line override (for messages)."""
    return f"key 'exclude' of {cfg.configs_dir / 'datasets' / f'{dataset}.yaml'} (or datasets.{dataset}.exclude=[...])"


def apply_exclude(listed: list[str], exclude: list[str], dataset: str, where: str) -> list[str]:
    """The listed units without the excluded ones, refusing ids the source does not list and excluding everything.

    A misspelt id must fail rather than exclude nothing: the broken unit would then run (and fail) again.

    Args:
        listed: the unit ids the source lists.
        exclude: the ids to leave out.
        dataset: dataset id, for messages.
        where: where `exclude` is set (`exclude_where`), for messages.

    Returns:
        The kept ids, in the order of `listed`.

    Raises:
        ValueError: an excluded id that is not listed (with the closest listed ids), or nothing left.
    """
    known = set(listed)
    unknown = [u for u in exclude if u not in known]
    if unknown:
        parts = []
        for u in unknown:
            close = difflib.get_close_matches(u, listed, n=3, cutoff=0.5)
            parts.append(f"{u!r} (closest listed: {', '.join(close)})" if close else repr(u))
        some = first_few(listed, k=10)
        raise ValueError(
            f"dataset {dataset!r}: {where} names unit(s) the source does not list: {'; '.join(parts)}; "
            f"its units: {some}"
        )
    dropped = set(exclude)
    kept = [u for u in listed if u not in dropped]
    if not kept:
        raise ValueError(
            f"dataset {dataset!r}: {where} excludes every one of its {len(listed)} unit(s); leave at least one in, "
            "or drop the dataset from the mix"
        )
    return kept


def exclusion_note(dataset: str, excluded: list[str]) -> str:
    """`dataset scared: 2 unit(s) excluded (exclude: a, b)`, what status and prepare say of a dataset's exclusions."""
    return f"dataset {dataset}: {len(excluded)} unit(s) excluded (exclude: {', '.join(excluded)})"


def plan_dataset(
    cfg: PrepareConfig,
    ds: DatasetConfig,
    hashes: FileHashCache,
    materialize: bool = False,
    stages: Collection[str] | None = None,
) -> DatasetPlan:
    """Make the dataset's source, list its units and compute every stage's key (or only the keys of `stages` and
    of the stages they read, directly or not: `upstream_closure`; the others' configs are not looked at, so e.g.
    `--only rectify` needs no video_depth weights).

    Nothing is written unless `materialize` is set: then a source with a `materialize()` method is asked to make
    its raw data exist first (what `prepare` does; a generated dataset is rendered there). Without it, a source
    with a `to_materialize() -> PendingRaw | None` method that still has something to make stops the planning
    (RawNotReady): its units and raw fingerprint, hence every key, are only known once the data exists.

    Units in `ds.exclude` are dropped right after the source lists them, before any fingerprint or key: they are
    in no stage's key, folder or manifest (so excluding one gives the dataset new keys, and per-unit reuse takes
    every other unit from the older folders).

    Under `cfg.strict_code` each key also holds the sha256 of the stage's code modules' source files.

    Raises:
        RawNotReady: (without `materialize`) the source's raw data is not made yet, saying what will be made.
        ValueError: bad unit ids (naming the dataset), an excluded id the source does not list or an `exclude`
            leaving no unit (naming the yaml key), a code module that cannot be found (strict_code), and whatever
            the source raises for bad raw data.
    """
    planned = ds.stages if stages is None else upstream_closure(ds.stages, cfg.registry.STAGES, stages)
    # the stages' configs first: a misspelt backend or a missing weights file fails before raw data is rendered
    files = {s: stage_files(cfg.registry.STAGES[s], ds.params[s]) for s in planned}
    source = cfg.registry.make_source(ds.name, ds.source)
    if materialize and callable(getattr(source, "materialize", None)):
        source.materialize(progress=cfg.progress)
    elif not materialize and callable(getattr(source, "to_materialize", None)):
        pending = source.to_materialize()
        if pending is not None:
            raise RawNotReady(ds.name, pending)
    units = sorted(source.units())
    if not units:
        raise ValueError(
            f"dataset {ds.name!r}: the source lists no units (check {cfg.configs_dir / 'datasets' / ds.name}.yaml)"
        )
    for u in units:
        check_unit_id(u, f"dataset {ds.name!r}")
    if len(set(units)) != len(units):
        raise ValueError(f"dataset {ds.name!r}: the source lists a unit twice")
    if ds.exclude:
        units = apply_exclude(units, ds.exclude, ds.name, exclude_where(cfg, ds.name))
    needs_raw = any(RAW in cfg.registry.STAGES[s].inputs for s in planned)
    raw_fp = raw_fingerprint(source, units) if needs_raw else None
    plans: dict[str, StagePlan] = {}
    code_memo: dict[str, str] = {}
    for s in planned:
        spec = cfg.registry.STAGES[s]
        params = ds.params[s]
        inputs = {i: (raw_fp.key if i == RAW else plans[i].key) for i in spec.inputs_in(ds.stages)}
        hashed = hash_param_files(s, params, files[s], hashes)
        params_json = to_jsonable(params)
        keyed = masked_params(params_json, hashed)
        code = code_hashes(spec, code_memo) if cfg.strict_code else None
        key = cache_key(s, spec.version, ds.name, keyed, inputs, hashed, code)
        plans[s] = StagePlan(
            dataset=ds.name,
            spec=spec,
            params=params,
            params_json=params_json,
            inputs=inputs,
            hashed_files=hashed,
            key=key,
            dirs=stage_dirs(cfg.cache_root, ds.name, s, key),
            code=code,
            key_params=keyed,
            raw_source=raw_fp.record() if RAW in inputs else None,
            raw_units=raw_fp.units if RAW in inputs else None,
        )
    return DatasetPlan(config=ds, source=source, units=units, stages=plans, excluded=sorted(ds.exclude))


def upstream_closure(order: Sequence[str], specs: Mapping[str, StageSpec], stages: Collection[str]) -> list[str]:
    """`stages` and every stage of `order` (a dataset's stages, in order) they read, directly or not: the stages
    whose keys theirs are made of. In `order`'s order."""
    reached = set(stages)
    for s in reversed(order):
        if s in reached:
            reached.update(i for i in specs[s].inputs_in(order) if i != RAW)
    return [s for s in order if s in reached]


def unplannable(cfg: PrepareConfig, ds: DatasetConfig, hashes: FileHashCache) -> dict[str, tuple[str, Exception]]:
    """Stage -> (the stage whose config planning refuses, what planning it raises), for each stage of `ds` whose
    own config planning refuses (a value `check_params` refuses, a missing weights file) and each stage that reads
    one, directly or not. Hashes the weights files into `hashes` (planning then finds them there), writes nothing;
    `plan_dataset(stages=...)` can plan the others."""
    out: dict[str, tuple[str, Exception]] = {}
    for s in ds.stages:  # in order: a stage's inputs come before it
        spec = cfg.registry.STAGES[s]
        upstream = next((out[i] for i in spec.inputs_in(ds.stages) if i in out), None)
        if upstream is not None:
            out[s] = upstream
            continue
        try:
            hash_param_files(s, ds.params[s], stage_files(spec, ds.params[s]), hashes)
        except Exception as e:  # noqa: BLE001 - whatever the stage's checks raise is what planning would raise
            out[s] = (s, e)
    return out


def stage_files(spec, params) -> list[Path]:
    """The files whose content enters the stage's key (`spec.hashed_files`), after `spec.check_params` accepted
    `params`: what planning asks of a stage's config, without hashing (read-only checks call it too).

    Raises:
        ValueError: a param value the stage refuses; whatever `hashed_files` raises for a missing file.
    """
    if spec.check_params is not None:
        spec.check_params(params)
    return spec.hashed_files(params) if spec.hashed_files is not None else []


def load_final(plan: StagePlan) -> dict[str, UnitRecord] | None:
    """The unit records of the stage's finished folder, or None if it has no manifest of this key."""
    path = plan.dirs.final / MANIFEST_NAME
    if not path.is_file():
        return None
    manifest = read_json(path)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("units"), list):
        raise ValueError(f"{path}: not a stage manifest (expected a mapping with a 'units' list)")
    if manifest.get("key") != plan.key:  # damage (see `read_final`), which the callers that repair it report
        return None
    return manifest_records(manifest, where=str(path))


def damaged_units(records: dict[str, UnitRecord], base: Path, rehash: bool) -> dict[str, str]:
    """Unit id -> reason, for units whose files no longer match their records (size check; sha256 if rehash)."""
    bad = {}
    for uid, rec in records.items():
        reason = check_unit_files(rec, base / uid, rehash=rehash)
        if reason:
            bad[uid] = reason
    return bad


def final_damage(plan: StagePlan, records: dict[str, UnitRecord], units: list[str], rehash: bool) -> dict[str, str]:
    """Unit -> what is wrong with it, for the `units` of a finished folder's `records`: files missing or of another
    size (sha256 too with `rehash`), or no record at all. The one check of a finished folder: `run_stage`, the
    unselected inputs and `status` all use it, so they agree on what is damaged."""
    bad = damaged_units({u: records[u] for u in units if u in records}, plan.dirs.final, rehash=rehash)
    bad.update({u: "no record in the manifest" for u in units if u not in records})
    return bad


def read_final(plan: StagePlan) -> tuple[dict[str, UnitRecord] | None, str | None]:
    """`load_final` for callers that go on past a damaged manifest: (records, None); (None, None) when there is no
    finished folder of this key; (None, why) when its manifest is missing or cannot be read (truncated, not JSON):
    damage that `prepare` repairs by reopening the folder, each unit's own record beside it checked and the intact
    units kept."""
    try:
        records = load_final(plan)
    except (OSError, ValueError) as e:
        return None, f"{MANIFEST_NAME} cannot be read ({e})"
    if records is None and plan.dirs.final.is_dir():
        path = plan.dirs.final / MANIFEST_NAME
        if not path.exists():
            # promotion renames a folder that holds its manifest already: only a copy cut short (cp, rsync) or a
            # deletion leaves the finished folder without one
            return None, f"{MANIFEST_NAME} is missing"
        # the folder is named after this key: a manifest of another is a copy or an edit gone wrong
        return None, f"{MANIFEST_NAME} holds key {str(read_json(path).get('key'))[:16]}, not this folder's"
    return records, None


def foreign_manifest(plan: StagePlan) -> bool:
    """Whether the stage's finished folder holds the manifest of another key: its unit records may be that key's
    too (a folder copied under this name), so none of them is trusted."""
    try:
        manifest = read_json(plan.dirs.final / MANIFEST_NAME)
    except (OSError, ValueError):
        return False
    return isinstance(manifest, dict) and isinstance(manifest.get("units"), list) and manifest.get("key") != plan.key


def finished_intact(plan: StagePlan, units: list[str]) -> bool:
    """Whether the stage's finished folder holds every unit with its files there (sizes), as `run_stage` finds a
    cached stage (a manifest that cannot be read is not intact)."""
    records, _ = read_final(plan)
    return records is not None and not final_damage(plan, records, units, rehash=False)
