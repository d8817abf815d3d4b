"""`prepare`: run every selected (dataset, stage), skipping what is cached and resuming what is partial.

Per stage: a finished folder whose manifest has the current key (and whose files still have their recorded
sizes) is up to date. Otherwise the `.partial` folder is (re)used: units with an intact record are kept, the others
run (in a process pool with workers > 1). When every unit has a record the manifest is written and the folder is
renamed to its final name. A failing unit writes `failed/<unit>.json` and the other units still run; the stage
then stays partial and the stages downstream of it are skipped for that dataset.

A stage under a new key does not rerun everything: each unit's record holds its input digest (`keys.unit_digest`:
stage, version, params, weights, adapter + options, the unit's OWN raw files, its upstream units' digests), and a
unit whose digest an older key folder of the same (dataset, stage) already has is hard-linked from there
(`pipeline.reuse`, `units._adopt`; a copy across filesystems) instead of run. So touching or adding one raw sequence
reruns that sequence's units only (and a downstream unit whenever its upstream unit's inputs changed, even if that
unit then wrote the same bytes: the digests chain, as a code edit must rerun what follows it), while a
param, weights or adapter-option change still reruns every unit. Reused units go through the same per-unit claim
and end in the same record as run ones; the outcome and summary say `12 reused, 1 ran`. Stages forced by `--force` /
`--from` never reuse; `RunOptions.reuse` (`--no-reuse`) turns it off. A dry run counts what it would reuse.

Several processes may prepare one key at once, sharded (`--shard I/N`) or not (the same command started twice);
a shard waiting for the others (`--wait-shards`) takes over the units of one whose process died on this machine
(each shard holds its own lock for its whole run, `pipeline.shards`).
Each unit is claimed with a per-unit flock (see `pipeline.units`): a unit another process holds is skipped and
counted as pending, and the folder is promoted only when every unit has a record and no unit is claimed. A run
left with units another process holds ends like a shard without `--wait-shards`: exit 0, the stage pending, one
line saying so. A forced recompute (`--force`, `--from`) deletes a stage's outputs only under the stage lock held
exclusive and only when no unit of it is claimed elsewhere; otherwise the stage (and what is forced downstream of it)
is left as it was and ends SKIPPED, exit 1 like a stage whose input is unfinished: what was asked was not done.
From planning a dataset to its end a prepare holds the run lock (`units.hold_run`) of every key it runs or reads, so a
`gc --yes` meanwhile keeps those folders even between two units, when it holds no other lock.
Pool workers die with the main process (`pool.die_with_parent`), so a SIGKILLed prepare leaves no process writing into
the cache or holding GPU memory.
With `workers: 1` the units run in the prepare process, each leaving a started marker while it runs; the next
prepare runs the units whose marker a dead process left after all the others, isolated in a worker process, so a
unit that crashes the prepare (segfault, OOM kill) stops the others only once (`_run_units`).
A worker that dies itself (segfault, OOM kill) fails only the unit it was running: the units a broken pool left
unfinished run again, those that were running one at a time, and one that kills its worker alone fails with the
signal (`pool.run_pooled`). Stages that are not selected (`--only`, `--from`) but are read by selected ones are checked
like a stage's own finished folder before anything is deleted: a damaged one keeps the stages reading it as they
were (SKIPPED), and the resume line adds it to `--only` (`_unselected_inputs`).
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import json
import logging
import os
import platform
import shlex
import shutil
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import yaml
from omegaconf import OmegaConf

from pipeline import stop
from pipeline.config import DatasetConfig, PrepareConfig
from pipeline.graph import parse_stage_list, select
from pipeline.keys import HASH_CACHE_NAME, FileHashCache
from pipeline.manifest import UnitRecord, build_manifest
from pipeline.plan import (
    DatasetPlan,
    RawNotReady,
    StagePlan,
    exclusion_note,
    final_damage,
    finished_intact,
    foreign_manifest,
    load_final,
    plan_dataset,
    read_final,
    unplannable,
)
from pipeline.pool import run_pooled
from pipeline.progress import Bar, progress_bar
from pipeline.reuse import find_donors, known_without_running, scan_records, unit_digests
from pipeline.shards import ShardFiles, ShardHold, ShardStart, dead_shard, shard_files
from pipeline.stage import RAW, UpstreamUnit
from pipeline.store import (
    FAILED_DIR,
    KEY_NAME,
    MANIFEST_NAME,
    RUN_INFO_NAME,
    dump_json,
    first_few,
    folder_lock,
    fsync_dir,
    read_json,
    remove_tree,
    write_json_atomic,
)
from pipeline.units import (
    BUSY,
    GONE,
    RAN,
    REUSED,
    Donor,
    UnitLocks,
    UnitResult,
    UnitTask,
    claimed_elsewhere,
    clear_stale_markers,
    crash_suspects,
    drop_temporaries,
    execute_unit,
    failed_path,
    hold_run,
    record_path,
    release,
    write_failure,
)

log = logging.getLogger(__name__)

# Outcome states of one (dataset, stage).
CACHED, DONE, FAILED, PENDING, SKIPPED, WOULD_RUN = "cached", "done", "failed", "pending", "skipped", "would run"


@dataclass
class RunOptions:
    """What `prepare` was asked to do (flags, not config)."""

    only: list[str] | None = None
    """Restrict to these stages."""
    from_: str | None = None
    """Run this stage and everything downstream of it, recomputing them."""
    force: bool = False
    """Recompute the selected stages even if cached."""
    dry_run: bool = False
    """Print what would run; write nothing."""
    verify: bool = False
    """Rehash every recorded file (not only sizes) before trusting it."""
    shard: tuple[int, int] | None = None
    """(index, count): run only units whose sorted position % count == index."""
    workers: int | None = None
    """Processes per stage (overrides the config's `workers`)."""
    wait_shards: float = 0.0
    """Sharded: seconds a shard waits, at each stage it finished its part of, for the other shards to finish theirs
    (so it goes on to the next stage in the same pass); 0 = do not wait (rerun the command to advance). A shard found
    dead meanwhile (one started on this machine whose process no longer holds its shard lock, `pipeline.shards`)
    has its units taken over by the waiting one (`_wait_for_shards`)."""
    poll_s: float = 10.0
    """How often a waiting shard looks for the stage's finished folder."""
    resume_cmd: str | None = None
    """The command line that resumes this run (printed on failure)."""
    reuse: bool = True
    """Take each unit whose input digest is unchanged from an older key's folder of the same (dataset, stage)
    (hard links) instead of running it; `--no-reuse` turns it off. Stages forced by --force / --from never reuse."""
    on_planned: Callable[[], None] | None = None
    """Called once, when the first dataset has been planned and before anything is written to the cache (the CLI
    records the invocation in gc's history there: a prepare whose every dataset fails to plan writes nothing, so
    it is not recorded)."""


@dataclass
class StageOutcome:
    """How one (dataset, stage) ended."""

    dataset: str
    """Dataset name."""
    stage: str
    """Stage name."""
    state: str
    """cached / done / failed / pending / skipped / would run."""
    done: int = 0
    """Units with a record."""
    total: int = 0
    """Units of the dataset."""
    failed: dict[str, str] = field(default_factory=dict)
    """Unit -> error, for units that failed in this run."""
    path: Path | None = None
    """The folder holding the outputs (final or partial)."""
    message: str = ""
    """Why it was skipped, etc."""
    ran: list[str] = field(default_factory=list)
    """Units run_unit was called for in this run."""
    reused: list[str] = field(default_factory=list)
    """Units taken from an older key's folder (same input digest) in this run; a dry run: those it would take."""
    known: dict[str, UnitRecord] = field(default_factory=dict, repr=False)
    """Dry run only: the records the stage would have without running anything (intact ones of its partial folder
    and the reusable ones), so a downstream stage can count what it would reuse."""
    busy: list[str] = field(default_factory=list)
    """Units skipped because another process held them (it is running them)."""
    refused: bool = False
    """A forced recompute (--force / --from) was refused because another prepare holds units of the stage:
    nothing of it was deleted and it did not run (state SKIPPED)."""
    disk_errno: int | None = None
    """The errno of a unit that failed on a full disk, quota or file-size limit (`units.full_disk_errno`): the stage
    stopped there, and the summary says what to free or raise rather than to leave units out."""

    cache_errno: int | None = None
    """The errno of a unit that failed because this stage's cache files cannot be written here
    (`units.cache_unwritable_errno`): the summary says to write the cache elsewhere rather than to leave units out."""

    @property
    def disk_full(self) -> bool:
        """A unit failed on a full disk, quota or file-size limit (`disk_errno`)."""
        return self.disk_errno is not None

    unplanned: bool = False
    """The dataset could not be planned (bad config or raw data, e.g. a root rendered with other settings): the
    stage did not run (state FAILED, `message` the error); rerunning the same command cannot help."""
    inputs_to_redo: list[str] = field(default_factory=list)
    """Upstream stages that were not selected (`--only`, `--from`) and that it could not read, damaged or not
    finished (state SKIPPED): the resume line selects them too, so their missing or damaged units are redone."""
    force_kept: bool = False
    """A forced stage (--force / --from) left as it was because of `inputs_to_redo`: nothing of it was deleted, so
    the resume line (which drops --force / --from) does not recompute it."""
    damaged: list[str] = field(default_factory=list)
    """Units whose record the promotion found not matching its files (`_finalise`) and dropped: they are among
    `failed`, and leaving them out (the exclude hint) is not the cure, a rerun redoes them."""
    failed_shards: dict[str, int] = field(default_factory=dict)
    """Failed unit -> the shard index it belongs to, for the failed units of other shards (taken over here from a
    dead shard): a rerun of this shard does not run them, so the resume line drops --shard."""


@dataclass
class PrepareResult:
    """All outcomes of one `prepare`."""

    outcomes: list[StageOutcome]
    """In the order they were processed."""
    cache_root: Path
    """Where outputs went."""
    excluded: dict[str, list[str]] = field(default_factory=dict)
    """Dataset -> the unit ids its config excludes (datasets without exclusions absent)."""
    configs_dir: Path | None = None
    """The configs folder composed from (where the dataset yamls of the exclude hint are)."""
    sharded: bool = False
    """The run was one shard (`--shard`): a pending stage may be waiting for the other shards."""
    shard: tuple[int, int] | None = None
    """The run's (index, count) when sharded."""

    @property
    def ok(self) -> bool:
        """False when a unit failed or a stage was skipped because its input is unfinished."""
        return all(o.state not in (FAILED, SKIPPED) for o in self.outcomes)

    def get(self, dataset: str, stage: str) -> StageOutcome:
        """The outcome of one (dataset, stage)."""
        for o in self.outcomes:
            if o.dataset == dataset and o.stage == stage:
                return o
        raise KeyError(f"no outcome for {stage}[{dataset}]")


def shard_units(units: list[str], shard: tuple[int, int] | None) -> list[str]:
    """This shard's units: positions in the sorted list with index % count == shard index."""
    if shard is None:
        return list(units)
    i, n = shard
    return [u for k, u in enumerate(sorted(units)) if k % n == i]


def _of_other_shards(units: list[str], shard: tuple[int, int], wanted) -> dict[str, int]:
    """Unit -> its shard index (sorted position % count, as `shard_units`), for the units of `wanted` that are not
    shard `shard`'s."""
    i, n = shard
    owner = {u: k % n for k, u in enumerate(sorted(units))}
    return {u: owner[u] for u in wanted if owner[u] != i}


def _ensure_partial(plan: StagePlan) -> bool:
    """Create the partial folder (with key.json) unless another shard promoted it to the final name meanwhile.

    Under the stage's lock: a shard that only checked for the finished folder before another one promoted the
    partial folder would otherwise recreate an empty partial folder beside the finished one.

    Returns:
        False when the finished folder exists (nothing to do).
    """
    with folder_lock(plan.dirs.lock):
        if load_final(plan) is not None:
            return False
        plan.dirs.partial.mkdir(parents=True, exist_ok=True)
        key_file = plan.dirs.partial / KEY_NAME
        text = dump_json(plan.key_info())
        if not key_file.is_file() or key_file.read_text(encoding="utf-8") != text:
            write_json_atomic(key_file, plan.key_info())
    return True


def _demote_final(plan: StagePlan, bad: dict[str, str]) -> None:
    """Turn a damaged finished folder back into a partial one without the damaged units' records.

    Under the stage's lock, and only if the finished folder is still there: a concurrent shard that saw the same
    damage may have demoted it first, and its partial folder (every intact unit) must not be deleted.
    """
    dirs = plan.dirs
    with folder_lock(dirs.lock):
        if not dirs.final.is_dir():  # its manifest is not read: the damage may be the manifest's own
            log.info("%s: another process already reopened %s", plan.label, dirs.final)
            return
        remove_tree(dirs.partial)  # with a finished folder beside it, a partial one only holds leftovers
        os.replace(dirs.final, dirs.partial)
        for name in (MANIFEST_NAME, RUN_INFO_NAME):
            (dirs.partial / name).unlink(missing_ok=True)
        for uid in bad:
            record_path(dirs.partial, uid).unlink(missing_ok=True)
        fsync_dir(dirs.root)


def _scan_partial(
    plan: StagePlan, units: list[str], mine: set[str], verify: bool, dry_run: bool
) -> dict[str, UnitRecord]:
    """Intact unit records in the partial folder. Records of this shard's units are checked (sizes; sha256 with
    verify) and a bad one is dropped so the unit reruns; other shards' records are only read."""
    part = plan.dirs.partial
    records, bad = scan_records(part, units, rehash=verify, checked=mine)
    for u, reason in bad.items():
        log.warning("%s: unit %s: %s; redoing it", plan.label, u, reason)
        if not dry_run:
            record_path(part, u).unlink(missing_ok=True)
    return records


def _read_partial(plan: StagePlan, units: list[str]) -> dict[str, UnitRecord]:
    """The records of `units` in the partial folder, only read (no unit's files are checked, nothing removed): what
    other processes or shards finished there."""
    return _scan_partial(plan, units, set(), verify=False, dry_run=True)


def _unit_bar(total: int, initial: int, desc: str, progress: bool) -> Bar:
    """The engine's counter over a stage's units: a tqdm bar on a terminal; into a log, a line per finished unit
    (units are coarse: each one done is news), below which the stages' own bars write lines of their own."""
    return progress_bar(total=total, initial=initial, desc=desc, unit="unit", disable=not progress, every_s=0)


def _run_units(tasks: list[UnitTask], workers: int, bar: Bar, registry_module: str | None) -> list[UnitResult]:
    """Run the units in this process (workers <= 1) or in worker processes (`pool.run_pooled`).

    With workers > 1 even a single unit goes to a worker, so a unit that crashes its process (the resume of a run
    where one did) fails alone instead of killing the prepare before its summary.

    In this process, each unit leaves a started marker while it runs (`UnitTask.mark_started`), so a unit that
    kills the process (segfault, OOM kill) is known to the next prepare. Units whose marker a dead process left
    (`units.crash_suspects`) run last, one at a time in a worker, after every other unit has run here: a second
    crash then fails only that unit, and the units after it in the list are no longer starved by it."""
    if workers > 1:
        return _pooled(tasks, workers, bar, registry_module)
    suspects = _suspects(tasks)
    results = []
    for t in tasks:
        if t.unit not in suspects:
            stop.check()  # a SIGTERM whose exception a weakref callback swallowed (pipeline/stop.py)
            results.append(execute_unit(t))
            bar.update(1)
            if results[-1].disk_full:  # every unit after it would fail alike, each after its own work
                log.error("unit %s: the disk is full; the stage's other units are not run", t.unit)
                return results
    return results + _pooled([t for t in tasks if t.unit in suspects], 1, bar, registry_module)


def _suspects(tasks: list[UnitTask]) -> set[str]:
    """The units of `tasks` (one stage's, sharing its `UnitLocks`) that were running when a process died (see
    `_run_units`), each logged once."""
    locks = next((t.locks for t in tasks if t.locks is not None), None)
    if locks is None:
        return set()
    first = tasks[0]
    found = crash_suspects(locks, [t.unit for t in tasks if t.locks is not None])
    for unit, marker in found.items():
        pid = "unknown" if marker.pid is None else str(marker.pid)
        where = f" on {marker.host}" if marker.host and marker.host != socket.gethostname() else ""
        log.warning(
            "unit %s of stage %s[%s] was running when a prepare process died (pid %s%s); running it isolated in a "
            "worker process",
            unit, first.resolve_spec().name, first.dataset, pid, where,
        )  # fmt: skip
    return set(found)


def _pooled(tasks: list[UnitTask], workers: int, bar: Bar, registry_module: str | None) -> list[UnitResult]:
    """`pool.run_pooled` of `tasks`, the specs sent by reference where the registry can be imported."""
    if not tasks:
        return []
    if registry_module is not None:
        # Workers import the registry and look the spec up by name: specs need not be picklable.
        tasks = [dataclasses.replace(t, spec=None, spec_ref=(registry_module, t.spec.name)) for t in tasks]
    return run_pooled(tasks, workers, bar)


def _importable_registry(cfg: PrepareConfig) -> str | None:
    """The registry's module name if worker processes can import it (else specs are pickled by value)."""
    name = cfg.registry.name
    mod = sys.modules.get(name)
    return name if mod is not None and getattr(mod, "STAGES", None) is cfg.registry.STAGES else None


def _finalise(plan: StagePlan, units: list[str], seconds: float, opts: RunOptions) -> bool:
    """Write the manifest (last) and rename partial -> final.

    Shards that finish at the same moment all get here: the stage's lock lets one at a time in, and each re-reads
    the state under it (so one shard never deletes another's temporaries, recreates a partial folder that was
    just promoted, or promotes a folder a third shard has reopened meanwhile).

    Claimers of units hold the same lock shared, so once no unit is claimed here none can start before the
    rename; a unit claimed by another writer (redoing it) leaves the folder partial. Newer keys' prepares linking
    files out of this folder hold units shared and do not block it (`units.claimed_elsewhere`).

    Every record's files are checked by size first, as the resume scan checks a shard's own units (a shard only
    reads the other shards' records): a record whose files are missing or cut short is dropped (no writer can hold
    its unit now), a failure report saying so written in its place (`_dropped_at_promotion` reads them back),
    and the folder stays partial.

    Returns:
        True when the finished folder exists afterwards (promoted here or by another shard); False when some
        unit no longer has a record (another shard found it damaged and is redoing it, or it was just found
        damaged here) or is claimed by another process.
    """
    dirs = plan.dirs
    with folder_lock(dirs.lock):
        if load_final(plan) is not None:
            return True  # a concurrent shard finalised the same key
        if not dirs.partial.is_dir():
            return False
        records, bad = scan_records(dirs.partial, units)  # by size, as the resume scan: one read of each record
        if len(records) + len(bad) != len(units):
            return False
        busy = claimed_elsewhere(UnitLocks(dirs.lock), units)
        if busy:
            log.info("%s: not promoting yet, another process holds unit(s) %s", plan.label, ", ".join(busy))
            return False
        if bad:
            for u, why in bad.items():
                log.warning("%s: unit %s: %s; not promoting, its record is dropped so a rerun redoes it", plan.label,
                            u, why)  # fmt: skip
                record_path(dirs.partial, u).unlink(missing_ok=True)
                write_failure(dirs.partial, u, f"{DAMAGED_AT_PROMOTION} ({why}); its record was dropped", "")
            return False
        drop_temporaries(dirs.partial)
        remove_tree(dirs.partial / FAILED_DIR)  # every unit has a record now, so these reports are stale
        # No unit is claimed and none can be now: a started marker left (a unit another process finished after
        # its first runner died) names no running unit; the finished key keeps none.
        clear_stale_markers(UnitLocks(dirs.lock))
        manifest = build_manifest(
            plan.spec.name,
            plan.spec.version,
            plan.key,
            plan.dataset,
            plan.key_info()["params"],
            plan.inputs,
            plan.hashed_files,
            list(records.values()),
        )
        run_info = {
            "finished_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "host": socket.gethostname(),
            "python": platform.python_version(),
            "seconds_last_run": round(seconds, 3),
            "shard": list(opts.shard) if opts.shard else None,
            "command": opts.resume_cmd,
            "params_here": plan.params_json,  # with this host's paths, which the key leaves out
        }
        write_json_atomic(dirs.partial / RUN_INFO_NAME, run_info)
        write_json_atomic(dirs.partial / MANIFEST_NAME, manifest)
        os.replace(dirs.partial, dirs.final)
        fsync_dir(dirs.root)
    return True


def _upstream_units(dplan: DatasetPlan, plan: StagePlan, finals: dict[str, dict[str, UnitRecord]], unit: str):
    out = {}
    for name in plan.upstream:
        rec = finals[name].get(unit)
        if rec is None:
            raise ValueError(f"{plan.label}: upstream {name!r} has no unit {unit!r}")
        base = dplan.stages[name].dirs.final / unit
        out[name] = UpstreamUnit(dir=base, files={f.path: base / f.path for f in rec.files}, info=rec.info)
    return out


def _donors(plan: StagePlan, units: list[str], upstream: dict[str, dict[str, UnitRecord]], reuse: bool):
    """(unit -> input digest, unit -> donor of an older key) for `units`; no donors when reuse is off."""
    digests = unit_digests(plan, units, upstream)
    return digests, (find_donors(plan.dirs, digests) if reuse else {})


def _ran_line(out: StageOutcome) -> str:
    """`12 reused, 1 ran` (what a summary says of a stage that reused units)."""
    return f"{len(out.reused)} reused, {len(out.ran)} ran"


def _would_run(
    plan: StagePlan,
    total: int,
    todo: int,
    records: dict[str, UnitRecord],
    donors: dict[str, Donor],
    when: str = "",
    path: Path | None = None,
) -> StageOutcome:
    """A dry run's outcome for a stage it would run, and its log line (`... would run 3 unit(s), reusing 2 of them
    from older keys (1/4 done) -> <final>`).

    Args:
        plan: the stage's plan.
        total: units of the dataset.
        todo: units it would run or reuse (this shard's units without a record).
        records: the intact records it holds already.
        donors: unit -> the older key's unit it would reuse.
        when: said after the count (" after its inputs": once its unfinished inputs have run).
        path: the folder its outputs are in now, if any.
    """
    reusing = f", reusing {len(donors)} of them from older keys" if donors else ""
    log.info(
        "%s would run %d unit(s)%s%s (%d/%d done) -> %s",
        plan.label,
        todo,
        when,
        reusing,
        len(records),
        total,
        plan.dirs.final,
    )
    return StageOutcome(
        dataset=plan.dataset,
        stage=plan.spec.name,
        state=WOULD_RUN,
        done=len(records),
        total=total,
        path=path,
        reused=sorted(donors),
        known={**records, **{u: d.record for u, d in donors.items()}},
    )


def run_stage(
    cfg: PrepareConfig,
    dplan: DatasetPlan,
    plan: StagePlan,
    opts: RunOptions,
    finals: dict[str, dict[str, UnitRecord]],
    reuse: bool = True,
    mine: list[str] | None = None,
) -> StageOutcome:
    """Bring one (dataset, stage) up to date (or, with dry_run, say what that would take).

    Args:
        cfg: composed config.
        dplan: the dataset's plan.
        plan: this stage's plan.
        opts: flags.
        finals: upstream stage name -> unit records of its finished folder (for every finished upstream; in a dry
            run also the records an unfinished upstream is known to get, see `StageOutcome.known`).
        reuse: take units with an unchanged input digest from older key folders (`opts.reuse`, and not forced).
        mine: the units to run; default: this shard's (all without --shard). A shard taking over a dead shard's
            units passes those (`_wait_for_shards`).
    """
    units = dplan.units
    n = len(units)
    dirs = plan.dirs
    out = StageOutcome(dataset=plan.dataset, stage=plan.spec.name, state=CACHED, total=n)
    if _check_final(plan, units, opts, out):
        return out
    mine = shard_units(units, opts.shard) if mine is None else mine
    records = _scan_partial(plan, units, set(mine), opts.verify, opts.dry_run) if dirs.partial.is_dir() else {}
    todo = [u for u in mine if u not in records]
    out.path = dirs.partial
    digests, donors = _donors(plan, todo, finals, reuse)
    if opts.dry_run:
        return _would_run(plan, n, len(todo), records, donors, path=dirs.partial)

    if not _ensure_partial(plan):
        out.done, out.path = n, dirs.final
        log.info("%s finished by another process (key %s)", plan.label, dirs.key16)
        return out
    workers = opts.workers or cfg.workers
    reusing = f" ({len(donors)} reused from older keys)" if donors else ""
    log.info(
        "%s: running %d unit(s)%s, %d/%d already done (key %s)", plan.label, len(todo), reusing, len(records), n,
        dirs.key16,
    )  # fmt: skip
    t0 = time.monotonic()
    failed: dict[str, str] = {}
    tasks = _unit_tasks(cfg, dplan, plan, opts, finals, todo, digests, donors, workers, failed)
    bar = _unit_bar(len(mine), len(mine) - len(todo), plan.label, cfg.progress)
    try:
        results = _run_units(tasks, workers, bar, _importable_registry(cfg))
    finally:
        bar.close()
    gone = _tally(plan, results, records, failed, out)
    # Other shards or processes may have finished units meanwhile: count every record before deciding.
    records.update(_read_partial(plan, [u for u in units if u not in records]))
    _settle(cfg, plan, units, records, failed, gone, time.monotonic() - t0, opts, out)
    return out


def _check_final(plan: StagePlan, units: list[str], opts: RunOptions, out: StageOutcome) -> bool:
    """Check the stage's finished folder of this key: True when `out` is final (cached, or in a dry run what
    redoing its damage would take); a damaged folder is reopened as the partial one (its intact units kept) and
    False returned, as when there is none."""
    n, dirs = len(units), plan.dirs
    records, unreadable = read_final(plan)
    if unreadable is not None:
        # another key's manifest: its unit records may be that key's as well, so every unit is redone
        foreign = foreign_manifest(plan)
        how = "every unit is redone" if foreign else "each unit's own record is checked, intact units are kept"
        log.warning("%s: the finished folder's %s; reopening it (%s)", plan.label, unreadable, how)
        if opts.dry_run:
            out.state, out.path = WOULD_RUN, dirs.final
            return True
        _demote_final(plan, dict.fromkeys(units, "another key's") if foreign else {})
        return False
    if records is None:
        return False
    bad = final_damage(plan, records, units, rehash=opts.verify)
    if not bad:
        out.done, out.path = n, dirs.final
        log.info("%s up to date (key %s), skipping", plan.label, dirs.key16)
        return True
    for uid, reason in sorted(bad.items()):
        log.warning("%s: finished output of unit %s is damaged: %s; redoing it", plan.label, uid, reason)
    if opts.dry_run:
        out.state, out.done, out.path = WOULD_RUN, n - len(bad), dirs.final
        log.info("%s would redo %d damaged unit(s) (key %s)", plan.label, len(bad), dirs.key16)
        return True
    _demote_final(plan, bad)
    return False


def _unit_tasks(
    cfg: PrepareConfig,
    dplan: DatasetPlan,
    plan: StagePlan,
    opts: RunOptions,
    finals: dict[str, dict[str, UnitRecord]],
    todo: list[str],
    digests: dict[str, str],
    donors: dict[str, Donor],
    workers: int,
    failed: dict[str, str],
) -> list[UnitTask]:
    """One task per unit of `todo`; a unit whose upstream records are missing goes to `failed` (with its report)
    instead."""
    runtime = cfg.runtime[plan.spec.name]
    source = dplan.source if RAW in plan.spec.inputs else None
    tasks = []
    for u in todo:
        try:
            upstream = _upstream_units(dplan, plan, finals, u)
        except ValueError as e:
            failed[u] = str(e)
            write_failure(plan.dirs.partial, u, str(e), "")
            continue
        tasks.append(
            UnitTask(
                plan.spec,
                plan.dataset,
                u,
                plan.params,
                runtime,
                plan.dirs.partial,
                source,
                upstream,
                locks=UnitLocks(plan.dirs.lock),
                progress=cfg.progress,
                digest=digests.get(u),
                donor=donors.get(u),
                verify=opts.verify,
                mark_started=workers <= 1,
                raw_hash=plan.raw_units.get(u) if plan.raw_units else None,
            )
        )
    return tasks


def _tally(
    plan: StagePlan,
    results: list[UnitResult],
    records: dict[str, UnitRecord],
    failed: dict[str, str],
    out: StageOutcome,
) -> bool:
    """Sort the units' results into `records`, `failed` and `out` (ran, reused, busy, failed, disk_full); True when
    a unit found its folder promoted by another process (the stage is finished there)."""
    out.ran = sorted(r.unit for r in results if r.status == RAN)
    out.reused = sorted(r.unit for r in results if r.status == REUSED)
    gone = False
    for r in results:
        if r.status == BUSY:
            out.busy.append(r.unit)
        elif r.status == GONE:
            gone = True
        elif r.record is not None:
            records[r.unit] = r.record
        else:
            failed[r.unit] = r.error or "unknown error"
            out.disk_errno = out.disk_errno or r.disk_errno
            out.cache_errno = out.cache_errno or r.cache_errno
            log.error("%s: unit %s failed: %s", plan.label, r.unit, r.error)
    out.failed = dict(sorted(failed.items()))
    if out.busy:
        log.info("%s: skipped unit(s) another process is running: %s", plan.label, ", ".join(out.busy))
    return gone


def _settle(
    cfg: PrepareConfig,
    plan: StagePlan,
    units: list[str],
    records: dict[str, UnitRecord],
    failed: dict[str, str],
    gone: bool,
    seconds: float,
    opts: RunOptions,
    out: StageOutcome,
) -> None:
    """The stage's state once its units ran: finished (promoted here or by another process), pending (another
    process or shard holds units), or failed; sets `out`'s state, counts and message."""
    n, dirs = len(units), plan.dirs
    out.done = len(records)
    promoting = out.done == n or gone
    if promoting and _finalise(plan, units, seconds, opts):
        out.state, out.done, out.path = DONE, n, dirs.final
        out.failed = {}  # another process finished the units that failed here
        log.info("%s done: %d units (%s) -> %s", plan.label, n, _ran_line(out), dirs.final)
    elif promoting and (damaged := _dropped_at_promotion(plan, records)):
        out.state, out.damaged = FAILED, sorted(damaged)
        for u, error in damaged.items():
            records.pop(u, None)
            failed[u] = error
        out.done, out.failed = len(records), dict(sorted(failed.items()))
        if opts.shard is not None:
            out.failed_shards = _of_other_shards(units, opts.shard, damaged)
        log.error("%s: %d unit(s) damaged; %d/%d units done", plan.label, len(damaged), out.done, n)
    elif out.done == n:
        out.state, out.done = PENDING, len(_read_partial(plan, units))
        out.message = f"{out.done}/{n} done; another process is running or redoing a unit"
        log.info("%s: %s", plan.label, out.message)
    elif failed:
        out.state = FAILED
        if out.disk_errno == errno.EFBIG:
            out.message = "a file reached this process's file-size limit (`ulimit -f`)"
        elif out.disk_full:
            free = _free_bytes(dirs.partial)
            left = f" ({free / 1e6:.0f} MB free)" if free is not None else ""
            out.message = f"the disk of {cfg.cache_root} is (nearly) full{left}"
        log.error("%s: %d unit(s) failed; %d/%d units done", plan.label, len(failed), out.done, n)
    elif out.busy or opts.shard is None:
        out.state = PENDING
        held = sorted(set(units) - set(records))  # busy units that finished meanwhile are among the done
        out.message = f"{out.done}/{n} done; {len(held)} unit(s) held by another prepare ({first_few(held)})"
        log.info("%s: %s", plan.label, out.message)
    else:
        out.state = PENDING
        log.info("%s: %d/%d done; other shards pending", plan.label, out.done, n)


DAMAGED_AT_PROMOTION = "found damaged when the stage was to be promoted"
"""How the failure report of a unit whose record `_finalise` dropped begins."""


def _dropped_at_promotion(plan: StagePlan, records: dict[str, UnitRecord]) -> dict[str, str]:
    """Unit -> error, for the units of `records` whose record `_finalise` has just dropped as damaged (it left a
    failure report beginning with `DAMAGED_AT_PROMOTION`; a unit another process is redoing has none)."""
    out = {}
    for u in records:
        if record_path(plan.dirs.partial, u).exists():
            continue
        try:
            error = read_json(failed_path(plan.dirs.partial, u)).get("error", "")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(error, str) and error.startswith(DAMAGED_AT_PROMOTION):
            out[u] = error
    return out


def _free_bytes(path: Path) -> int | None:
    """Free bytes on the filesystem of `path` for this user, None where that cannot be asked."""
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None


def _wait_for_shards(
    plan: StagePlan,
    out: StageOutcome,
    opts: RunOptions,
    units: list[str],
    files: ShardFiles,
    dead: dict[int, ShardStart],
    take_over: Callable[[list[str]], StageOutcome],
) -> StageOutcome:
    """Poll until the shard that finishes last has promoted the stage (then it counts as cached here) or until
    `opts.wait_shards` seconds have passed (then it stays pending). Shards of an array that do not all run at once
    (a throttled `--array=0-63%8`) would wait for shards that cannot start: the deadline ends that.

    A shard whose process died (`_dead_shards`: its started record names this machine and nobody holds its shard
    lock, see `pipeline.shards`) would never finish its part: its units without a record are taken over, run here
    (`take_over`, through the same per-unit claims, so a rerun of that shard or another waiting shard running them
    too only finds them busy), and the wait goes on for the live shards. The lock spans the whole run of a shard, so
    this also holds for the stages and datasets the dead shard never reached, and for a shard killed while waiting.

    Args:
        plan: the stage's plan.
        out: this shard's outcome of the stage (pending).
        opts: flags (`wait_shards`, `poll_s`, `shard`).
        units: every unit of the dataset.
        files: the array's shard files (`shards.shard_files`).
        dead: the shards found dead so far, updated (`_dead_shards`).
        take_over: runs the given units of the stage here (`run_stage` with `mine`), returning its outcome.
    """
    deadline = time.monotonic() + opts.wait_shards
    log.info("%s: waiting up to %.0f s for the other shards", plan.label, opts.wait_shards)
    while True:
        if load_final(plan) is not None:
            log.info("%s: the other shards finished -> %s", plan.label, plan.dirs.final)
            return dataclasses.replace(out, state=CACHED, done=out.total, path=plan.dirs.final)
        abandoned = _dead_shards(plan, units, opts.shard, files, dead)
        if abandoned:
            shards = ", ".join(f"{k}/{opts.shard[1]}" for k in sorted(dead))
            log.info("%s: running %d unit(s) of dead shard(s) %s here", plan.label, len(abandoned), shards)
            taken = take_over(abandoned)
            out = dataclasses.replace(taken, ran=sorted(out.ran + taken.ran), reused=sorted(out.reused + taken.reused))
            out.failed_shards = _of_other_shards(units, opts.shard, out.failed)
            if out.state != PENDING:  # done (promoted here), or a unit taken over failed
                return out
        left = deadline - time.monotonic()
        if left <= 0:
            log.warning("%s: still waiting for other shards after %.0f s", plan.label, opts.wait_shards)
            return out
        time.sleep(min(opts.poll_s, left))


def _dead_shards(
    plan: StagePlan, units: list[str], shard: tuple[int, int], files: ShardFiles, dead: dict[int, ShardStart]
) -> list[str]:
    """The units to take over from dead shards: those of the shards dead now (`shards.dead_shard`: its started
    record names this machine and nobody holds its lock) without a record and without a claim.

    Asked again at every poll, so a shard that runs again (a requeued copy holds its lock) gets its units back;
    `dead` (shard index -> the record that showed it dead) holds the shards found dead, each logged once.
    A shard of another machine of a shared cache cannot be asked: it is waited for as before.
    """
    i, n = shard
    newly = []
    for k in range(n):
        if k == i:
            continue
        rec = dead_shard(files, k)
        if rec is None:
            if dead.pop(k, None) is not None:
                log.info("%s: shard %d/%d runs again (a requeued copy holds its lock); leaving its units to it",
                         plan.label, k, n)  # fmt: skip
            continue
        if k not in dead:
            dead[k] = rec
            newly.append(k)
    if not dead:  # the usual poll: no record is read
        return []
    owner = _of_other_shards(units, shard, units)
    records = _read_partial(plan, units)
    open_units = [u for u in owner if u not in records]
    for k in newly:
        rec = dead[k]
        theirs = [x for x in open_units if owner[x] == k]
        log.warning(
            "%s: shard %d/%d is dead: its prepare (pid %s, started on this machine at %s) no longer holds %s "
            "(killed, preempted, out of memory?); taking over its %d unit(s) without a record here (%s)",
            plan.label, k, n, rec.pid if rec.pid is not None else "?", rec.started_utc or "?", files.lock(k),
            len(theirs), first_few(theirs),
        )  # fmt: skip
    # not under the stage lock: a unit claimed right after this is only found busy when it is run
    theirs = [u for u in open_units if owner[u] in dead]
    held = set(claimed_elsewhere(UnitLocks(plan.dirs.lock), theirs))
    return [u for u in theirs if u not in held]


def _force_clear(plan: StagePlan, units: list[str], mine: list[str] | None) -> list[str]:
    """Drop a stage's cached and partial outputs so it is recomputed (and a plain rerun resumes it).

    Under the stage lock held exclusive, so no unit can be claimed meanwhile; if another process holds a claim on
    one of the units this run would recompute, nothing is deleted: that process is writing into the partial
    folder, and its records (computed before the forced rerun) would be taken as this run's.

    A shard (mine = its units) only drops its own units' records from the partial folder and checks only its own
    units: the other shards of the same forced array share that folder and may be running theirs already.

    Args:
        plan: the stage's plan.
        units: every unit of the dataset.
        mine: this shard's units, or None when not sharded.

    Returns:
        The units another process holds (sorted; nothing was deleted then), or [] once the outputs are dropped.
    """
    with folder_lock(plan.dirs.lock):
        busy = claimed_elsewhere(UnitLocks(plan.dirs.lock), units if mine is None else mine)
        if busy:
            return sorted(busy)
        if plan.dirs.final.exists():
            log.info("%s: --force/--from: removing %s", plan.label, plan.dirs.final)
            remove_tree(plan.dirs.final)
        if mine is None:
            remove_tree(plan.dirs.partial)
        else:
            for u in mine:
                record_path(plan.dirs.partial, u).unlink(missing_ok=True)
    return []


def _refused_outcome(plan: StagePlan, total: int, busy: list[str], held_inputs: list[str]) -> StageOutcome:
    """The outcome of a forced stage left alone (one warning line): another prepare holds `busy` of its units, or
    `held_inputs` (upstream stages) were left alone for that reason."""
    if busy:
        why = f"another prepare holds {len(busy)} unit(s) of stage {plan.spec.name} of dataset {plan.dataset} "
        why += f"({first_few(busy)})"
    else:
        why = f"input {', '.join(held_inputs)} of dataset {plan.dataset} was not recomputed (another prepare holds "
        why += "units of it)"
    msg = f"--force/--from not applied: {why}; nothing of it was deleted; rerun when it has finished"
    log.warning("%s skipped: %s", plan.label, msg)
    return StageOutcome(
        dataset=plan.dataset, stage=plan.spec.name, state=SKIPPED, total=total, message=msg, busy=busy, refused=True
    )


def _unmade_dry_run(ds: DatasetConfig, err: RawNotReady, specs, only, from_, force: bool) -> list[StageOutcome]:
    """What a dry run says of a dataset whose raw data the real run makes first (a synthetic root not rendered
    yet): that it will be made, then every selected stage would run on all its units. Keys hold the raw files'
    fingerprint, so nothing can be cached for data that does not exist: a stage that is not selected is not
    finished by then, and the selected stages reading it would be skipped."""
    pending = err.pending
    log.info("dataset %s: %s", ds.name, pending.sentence())
    total = len(pending.units) if pending.units is not None else 0
    count = f"{total} unit(s)" if pending.units is not None else "every unit (how many is known once it is made)"
    selected, _ = select(ds.stages, specs, only=only, from_=from_, force=force)
    will_finish: set[str] = set()
    out = []
    for s in ds.stages:
        if s not in selected:
            continue
        label = f"{s}[{ds.name}]"
        blocked = [u for u in specs[s].inputs_in(ds.stages) if u != RAW and u not in will_finish]
        if blocked:
            msg = (
                f"input {', '.join(blocked)} not finished (not selected, and nothing is cached before the raw data is)"
            )
            log.warning("%s skipped: %s", label, msg)
            out.append(StageOutcome(dataset=ds.name, stage=s, state=SKIPPED, total=total, message=msg))
            continue
        log.info("%s would run %s once the raw data is %s (key known then)", label, count, pending.action)
        out.append(StageOutcome(dataset=ds.name, stage=s, state=WOULD_RUN, total=total, message=pending.sentence()))
        will_finish.add(s)
    return out


def _unselected_inputs(
    dplan: DatasetPlan, selected: list[str], units: list[str], verify: bool
) -> tuple[dict[str, dict[str, UnitRecord]], dict[str, str]]:
    """Check the finished folders of the stages that are not selected but that selected stages read.

    A stage's own finished folder is checked on every run (`run_stage`), an unselected one is not run at all: its
    files must be checked here, before a forced stage downstream of it is deleted, or that stage would be deleted
    and then fail on the damaged file (and so would every resume of it).

    Args:
        dplan: the dataset's plan.
        selected: the selected stages.
        units: the units the selected stages will read (this shard's, or all).
        verify: compare sha256 too (`--verify`), not only sizes.

    Returns:
        (stage -> its records, for every finished one, damaged or not; stage -> what is wrong, for the damaged
        ones). A stage that is not finished is in neither.
    """
    needed = [s for s in dplan.stages if s not in selected and any(s in dplan.stages[t].upstream for t in selected)]
    finished: dict[str, dict[str, UnitRecord]] = {}
    damaged: dict[str, str] = {}
    for s in needed:
        plan = dplan.stages[s]
        records, unreadable = read_final(plan)
        if unreadable is not None:
            log.warning("%s: the finished folder's %s", plan.label, unreadable)
            damaged[s] = f"is damaged in {plan.dirs.final} (its {unreadable})"
            continue
        if records is None:
            continue
        finished[s] = records  # damaged or not: they still plan the stages below (the cached ones read none of it)
        bad = final_damage(plan, records, units, verify)
        if bad:
            for u, reason in sorted(bad.items()):
                log.warning("%s: finished output of unit %s is damaged: %s", plan.label, u, reason)
            listed = [f"unit {u}: {bad[u]}" for u in sorted(bad)]
            damaged[s] = f"is damaged in {plan.dirs.final} ({first_few(listed, sep='; ', unit='unit(s)')})"
    return finished, damaged


def _unreadable_input_outcomes(
    dplan: DatasetPlan,
    selected: list[str],
    forced: list[str],
    intact: dict[str, dict[str, UnitRecord]],
    damaged: dict[str, str],
) -> dict[str, StageOutcome]:
    """SKIPPED outcomes of the selected stages that read a damaged unselected stage (`_unselected_inputs`), directly
    or through another such stage: none of them runs, and a forced one is not deleted."""
    out: dict[str, StageOutcome] = {}
    if not damaged:
        return out
    for s in dplan.stages:
        if s not in selected:
            continue
        plan = dplan.stages[s]
        bad = [u for u in plan.upstream if u in damaged]
        held = [u for u in plan.upstream if u in out]
        if not bad and not held:
            continue
        if s not in forced and finished_intact(plan, dplan.units):
            continue  # cached: it reads none of its inputs (run_stage says CACHED)
        parts = [f"input {dplan.stages[u].label} {damaged[u]}" for u in bad]
        parts += [f"input {dplan.stages[u].label} did not run (its input is damaged)" for u in held]
        keep = "nothing of it was deleted (--force/--from not applied)" if s in forced else "nothing of it ran"
        msg = f"{'; '.join(parts)}; {keep}"
        log.warning("%s skipped: %s", plan.label, msg)
        redo = sorted(set(bad) | {r for u in held for r in out[u].inputs_to_redo})
        out[s] = StageOutcome(
            dataset=plan.dataset,
            stage=s,
            state=SKIPPED,
            total=len(dplan.units),
            message=msg,
            inputs_to_redo=redo,
            force_kept=s in forced,
        )
    return out


def _redo_of(stage: str, selected: list[str], outcomes: list[StageOutcome], dataset: str) -> list[str]:
    """The unselected stages a resume must add to run `stage`: itself when it is not selected, else those its own
    outcome in `outcomes` needs."""
    if stage not in selected:
        return [stage]
    for o in outcomes:
        if o.dataset == dataset and o.stage == stage:
            return list(o.inputs_to_redo)
    return []


def prepare(cfg: PrepareConfig, opts: RunOptions | None = None) -> PrepareResult:
    """Run the selected stages of every dataset of the mix.

    Raises:
        ValueError: bad --only / --from names or shard.
    """
    opts = opts or RunOptions()
    specs = cfg.registry.STAGES
    only = parse_stage_list(",".join(opts.only), specs, "--only") if opts.only else None
    from_ = None
    if opts.from_:
        names = parse_stage_list(opts.from_, specs, "--from")
        if len(names) != 1:  # keeping the first would silently drop the others
            raise ValueError(
                f"--from {opts.from_!r}: takes one stage (it and everything downstream of it run); "
                "to run several chosen stages use --only a,b"
            )
        from_ = names[0]
    if opts.shard is not None:
        i, k = opts.shard
        if not (k >= 1 and 0 <= i < k):
            raise ValueError(f"--shard {i}/{k}: expected I/N with 0 <= I < N")
    hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=opts.dry_run)
    outcomes: list[StageOutcome] = []
    run_locks: list[int | None] = []  # `units.hold_run` of every key this prepare works on, released at its end
    # Held for the whole run, so waiting shards can tell this one alive (`pipeline.shards`); its started record
    # stays when the run raises (killed by SIGTERM, Ctrl-C, a bug): this shard's units will not be finished by it.
    shard = None
    if opts.shard is not None and not opts.dry_run:
        shard = ShardHold(shard_files(cfg.cache_root, cfg.mix, opts.shard[1]), opts.shard[0])
    clean = False
    try:
        _prepare_datasets(cfg, opts, hashes, only, from_, outcomes, run_locks)
        clean = True
    finally:
        for fd in run_locks:
            release(fd)
        if shard is not None:
            shard.release(clean)
    hashes.save()
    excluded = {n: list(d.exclude) for n, d in cfg.datasets.items() if d.exclude}
    return PrepareResult(
        outcomes=outcomes,
        cache_root=cfg.cache_root,
        excluded=excluded,
        configs_dir=cfg.configs_dir,
        sharded=opts.shard is not None,
        shard=opts.shard,
    )


def _prepare_datasets(
    cfg: PrepareConfig,
    opts: RunOptions,
    hashes: FileHashCache,
    only: list[str] | None,
    from_: str | None,
    outcomes: list[StageOutcome],
    run_locks: list[int | None],
) -> None:
    """The body of `prepare`: plan and run each dataset, appending to `outcomes`; every run lock taken goes to
    `run_locks` (the caller releases them once all datasets are done)."""
    specs = cfg.registry.STAGES
    dead_shards: dict[int, ShardStart] = {}  # shard index -> the record that showed it dead (`_dead_shards`)
    files = shard_files(cfg.cache_root, cfg.mix, opts.shard[1]) if opts.shard else None
    for name, ds in cfg.datasets.items():
        selected, forced = select(ds.stages, specs, only=only, from_=from_, force=opts.force)
        dplan = _plan_or_fail(cfg, ds, hashes, opts, only, from_, selected, outcomes)
        if dplan is None:
            continue
        if opts.on_planned is not None:
            opts.on_planned()
            opts = dataclasses.replace(opts, on_planned=None)
        if dplan.excluded:
            log.info("%s", exclusion_note(name, dplan.excluded))
        if not opts.dry_run:
            # From here to the end of the prepare gc must leave these keys' folders alone: the partial folders it
            # fills between units hold no other lock, and the finished inputs it reads hold none at all.
            held = set(selected) | {u for s in selected for u in dplan.stages[s].upstream}
            run_locks += [hold_run(UnitLocks(p.dirs.lock)) for s, p in dplan.stages.items() if s in held]
        mine = shard_units(dplan.units, opts.shard) if opts.shard else None
        # Before anything is deleted: the unselected inputs are read as they are, so check them as a stage's own
        # finished folder is checked (sizes; sha256 with --verify).
        inputs, damaged = _unselected_inputs(dplan, selected, mine or dplan.units, opts.verify)
        unreadable = _unreadable_input_outcomes(dplan, selected, forced, inputs, damaged)
        deleting = set() if opts.dry_run else forced  # a dry run deletes nothing
        refused, kept = _clear_forced(dplan, selected, deleting, inputs, unreadable, mine)
        finals: dict[str, dict[str, UnitRecord]] = {}
        known: dict[str, dict[str, UnitRecord]] = {}  # dry run: records unfinished stages would get without running
        will_finish: set[str] = set()  # dry run: stages that would be finished by the time downstream runs
        states: dict[str, str] = {}
        for s in ds.stages:
            stop.check()
            if s not in dplan.stages:  # neither selected nor read (`planned`)
                continue
            plan = dplan.stages[s]
            if s in unreadable:
                states[s] = SKIPPED
                outcomes.append(unreadable[s])
                continue
            if s in refused:
                states[s] = SKIPPED
                outcomes.append(refused[s])
                continue
            if s not in selected:
                if s in inputs:
                    finals[s] = inputs[s]
                    will_finish.add(s)
                continue
            blocked = [u for u in plan.upstream if u not in finals and u not in will_finish]
            if blocked and s not in forced and finished_intact(plan, dplan.units):
                blocked = []  # cached at its key: it reads none of its inputs (run_stage says CACHED)
            if blocked:
                # Waiting on other shards is the normal course of a sharded run, not a failure.
                waiting = all(states.get(u) == PENDING for u in blocked)
                state = PENDING if waiting else SKIPPED
                other = "other shards" if opts.shard is not None else "another prepare"
                msg = f"input {', '.join(blocked)} " + (f"pending on {other}" if waiting else "not finished")
                redo = sorted({r for u in blocked for r in _redo_of(u, selected, outcomes, name)})
                if redo and not waiting:
                    msg += f" ({', '.join(redo)} not selected)"
                if s in kept:
                    msg += "; --force/--from not applied: nothing of it was deleted"
                log.warning("%s skipped: %s", plan.label, msg)
                states[s] = state
                o = StageOutcome(dataset=name, stage=s, state=state, total=len(dplan.units), message=msg)
                if not waiting:
                    o.inputs_to_redo, o.force_kept = redo, s in kept
                outcomes.append(o)
                continue
            if opts.dry_run and s in forced:
                log.info(
                    "%s would be recomputed (%d units, forced) -> %s", plan.label, len(dplan.units), plan.dirs.final
                )
                outcomes.append(StageOutcome(dataset=name, stage=s, state=WOULD_RUN, total=len(dplan.units)))
                will_finish.add(s)
                continue
            reuse = opts.reuse and s not in forced
            if opts.dry_run and any(u not in finals for u in plan.upstream):
                # Units whose every upstream record is known already (cached, or reused there) can be digested;
                # the same function status counts with, so the two agree.
                upstream = {u: finals.get(u, known.get(u, {})) for u in plan.upstream}
                held, donors = known_without_running(plan, dplan.units, upstream, reuse)
                todo = len(dplan.units) - len(held)
                o = _would_run(plan, len(dplan.units), todo, held, donors, when=" after its inputs")
            else:
                o = run_stage(cfg, dplan, plan, opts, {**known, **finals}, reuse=reuse)
            if o.state == WOULD_RUN:
                known[s] = o.known
            if o.state == PENDING and opts.shard is not None and opts.wait_shards > 0:
                # run_stage(..., mine=units): how a dead shard's units are run here
                take_over = functools.partial(run_stage, cfg, dplan, plan, opts, {**known, **finals}, reuse)
                o = _wait_for_shards(plan, o, opts, dplan.units, files, dead_shards, take_over)
            outcomes.append(o)
            states[s] = o.state
            if o.state in (CACHED, DONE):
                finals[s] = load_final(plan) or {}
            if o.state in (CACHED, DONE, WOULD_RUN):
                will_finish.add(s)


def _plan_or_fail(
    cfg: PrepareConfig,
    ds: DatasetConfig,
    hashes: FileHashCache,
    opts: RunOptions,
    only: list[str] | None,
    from_: str | None,
    selected: list[str],
    outcomes: list[StageOutcome],
) -> DatasetPlan | None:
    """The dataset's plan, or None after appending the outcomes of a dataset that cannot be planned (a dry run's
    unmade raw data, or the error, once, for every stage). With --only / --from the stages neither selected nor read
    are not planned: their configs do not matter."""
    planned = selected if only is not None or from_ is not None else None
    try:
        return plan_dataset(cfg, ds, hashes, materialize=not opts.dry_run, stages=planned)
    except RawNotReady as e:  # dry run only: the real run makes the raw data first
        outcomes.extend(_unmade_dry_run(ds, e, cfg.registry.STAGES, only, from_, opts.force))
    except Exception as e:  # noqa: BLE001 - one dataset's bad raw data does not stop the others
        # The error itself is printed once, by the summary: here only that the dataset's stages do not run.
        log.error("dataset %s cannot be planned (%s, see the summary): no stage of it runs", ds.name, type(e).__name__)
        msg = f"{type(e).__name__}: {e}" + (_runnable_meanwhile(cfg, ds, hashes, e) if planned is None else "")
        outcomes += [StageOutcome(ds.name, s, FAILED, message=msg, unplanned=True) for s in ds.stages]
    return None


def _clear_forced(
    dplan: DatasetPlan,
    selected: list[str],
    forced: set[str],
    inputs: dict[str, dict[str, UnitRecord]],
    unreadable: dict[str, StageOutcome],
    mine: list[str] | None,
) -> tuple[dict[str, StageOutcome], set[str]]:
    """Delete the outputs of the forced stages that can run (`_force_clear`), in order; returns (stage -> refused
    outcome: another process holds its units, or an input it reads was itself refused; the forced stages left as
    they were because an input cannot be read)."""
    refused: dict[str, StageOutcome] = {}
    kept: set[str] = set()
    for s, plan in dplan.stages.items():
        if s not in forced:
            continue
        if s in unreadable or any(u in kept or (u not in selected and u not in inputs) for u in plan.upstream):
            kept.add(s)  # it cannot run: keep its outputs until a rerun that can
            continue
        held = [u for u in plan.upstream if u in refused]
        if held:  # it cannot run on an input left as it was: keep its outputs too, until the rerun
            refused[s] = _refused_outcome(plan, len(dplan.units), [], held)
            continue
        busy = _force_clear(plan, dplan.units, mine)
        if busy:
            refused[s] = _refused_outcome(plan, len(dplan.units), busy, [])
    return refused, kept


def _runnable_meanwhile(cfg: PrepareConfig, ds: DatasetConfig, hashes: FileHashCache, err: Exception) -> str:
    """For a dataset whose planning failed on a stage's config (a missing weights file, say): the `--only` that runs
    the stages not needing that stage meanwhile, as a clause to append to the error; "" when there are none, or the
    failure was another (raw data)."""
    if not isinstance(err, FileNotFoundError):  # a misspelt value is fixed at once; a file may take a download
        return ""
    blocked = unplannable(cfg, ds, hashes)
    roots = sorted({root for root, e in blocked.values() if type(e) is type(err) and str(e) == str(err)})
    runnable = [s for s in ds.stages if s not in blocked]
    if not roots or not runnable:
        return ""
    return f" (the stages that do not read {', '.join(roots)} can run meanwhile: --only {','.join(runnable)})"


def _flow_list(units: list[str]) -> str:
    """`[u1, u2]` as YAML reads it back as these strings: an id YAML would misread (`007`, `a,b`) in double quotes,
    which are JSON's (valid YAML) and, unlike YAML's single quotes, stay readable inside a shell's single quotes."""
    items = []
    for u in units:
        plain = yaml.safe_dump([u], default_flow_style=True, width=1 << 30).strip()[1:-1]
        items.append(plain if plain == u and _reads_back(plain, u) else json.dumps(u))
    return "[" + ", ".join(items) + "]"


def _reads_back(item: str, unit: str) -> bool:
    """Whether omegaconf (which reads both the yaml file and the override, with its own float / int grammar:
    `1e3` is a float to it, not to PyYAML) reads the flow-list item `item` back as the string `unit`."""
    try:
        got = OmegaConf.to_container(OmegaConf.from_dotlist([f"x=[{item}]"]))["x"]
    except Exception:  # noqa: BLE001 -- any parse failure means: quote it
        return False
    return got == [unit]


def exclude_hint(result: PrepareResult, dataset: str, failed: list[str]) -> str:
    """The line telling how to leave a dataset's failed units out: its yaml's `exclude:` and the override, each
    listing the units excluded already too (an override replaces the list), the override quoted for a shell."""
    ids = sorted(set(result.excluded.get(dataset, [])) | set(failed))
    flow = _flow_list(ids)
    yaml_path = Path(result.configs_dir or "configs") / "datasets" / f"{dataset}.yaml"
    verb = "set" if result.excluded.get(dataset) else "add"
    override = shlex.quote(f"datasets.{dataset}.exclude={flow}")
    return f"  to leave them out: {verb} exclude: {flow} in {yaml_path} (or pass {override})"


def with_only_added(cmd: str, stages: list[str]) -> str:
    """`cmd` (a shell line) with `stages` added to its `--only` list, in front (the engine runs stages in the
    pipeline's order whatever the list's); a command without --only runs every stage already and is returned as is."""
    argv = shlex.split(cmd)
    for i, a in enumerate(argv):
        if a == "--only" and i + 1 < len(argv):
            at, value = i + 1, argv[i + 1]
        elif a.startswith("--only="):
            at, value = i, a.removeprefix("--only=")
        else:
            continue
        have = [x for x in value.split(",") if x]
        merged = ",".join([x for x in stages if x not in have] + have)
        argv[at] = merged if at == i + 1 else f"--only={merged}"
        return shlex.join(argv)
    return cmd


def without_shard(cmd: str) -> str:
    """`cmd` (a shell line) without its `--shard` and `--wait-shards` (and their values): the unsharded command."""
    argv = shlex.split(cmd)
    kept, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in ("--shard", "--wait-shards"):
            skip = True
        elif not a.startswith(("--shard=", "--wait-shards=")):
            kept.append(a)
    return shlex.join(kept)


def _shard_count(result: PrepareResult) -> int:
    """N of the run's `--shard I/N` (summary lines name shards as k/N)."""
    return result.shard[1] if result.shard else 1


def summary(result: PrepareResult, resume_cmd: str | None) -> list[str]:
    """Closing lines: what failed (k of n units done) and how to leave the failed units out, what was skipped,
    where outputs went, how to resume. A dataset that could not be planned is one error naming its stages, and
    gets no resume line (rerunning cannot help it)."""
    lines = []
    failed_units: dict[str, set[str]] = {}
    last_failed: dict[str, int] = {}  # dataset -> index of its last outcome with failed units: the hint goes there
    for i, o in enumerate(result.outcomes):
        if o.state == FAILED and o.failed:
            failed_units.setdefault(o.dataset, set()).update(o.failed)
            last_failed[o.dataset] = i
    unplanned_shown: set[str] = set()
    for i, o in enumerate(result.outcomes):
        label = f"{o.stage}[{o.dataset}]"
        if o.unplanned:
            if o.dataset not in unplanned_shown:  # one error per dataset, not one per stage
                unplanned_shown.add(o.dataset)
                stages = [f"{u.stage}[{u.dataset}]" for u in result.outcomes if u.unplanned and u.dataset == o.dataset]
                lines.append(f"FAILED {', '.join(stages)}: not run, dataset {o.dataset} cannot be planned: {o.message}")
            continue
        if o.reused and o.state == WOULD_RUN:
            lines.append(f"{label}: would reuse {len(o.reused)} of {o.total} unit(s) from older keys")
        elif o.reused:
            lines.append(f"{label}: {_ran_line(o)} (units with unchanged inputs were taken from older keys)")
        if o.state == FAILED:
            lines.append(f"FAILED {label}: {o.done}/{o.total} units done" + (f" ({o.message})" if o.message else ""))
            lines.extend(f"  unit {u}: {err}" for u, err in o.failed.items())
            if o.failed_shards:
                theirs = ", ".join(f"{u} (shard {k}/{_shard_count(result)})" for u, k in o.failed_shards.items())
                lines.append(f"  run here for dead shards: {theirs}")
            if o.path is not None:
                lines.append(f"  details: {o.path / FAILED_DIR}/<unit>.json")
            if o.disk_full:  # leaving units out cannot help: every unit needs space
                fix = "raise `ulimit -f`" if o.disk_errno == errno.EFBIG else f"free space under {result.cache_root}"
                lines.append(f"  {fix} (or give cache_root= a larger disk), then resume")
            elif o.cache_errno is not None:  # leaving units out cannot help: no unit can be written here
                lines.append(
                    f"  the cache under {result.cache_root} cannot be written here ({os.strerror(o.cache_errno)}): fix "
                    "its permissions or pass cache_root=<a folder you can write>, then resume"
                )
            elif last_failed.get(o.dataset) == i and not set(failed_units[o.dataset]) <= set(o.damaged):
                lines.append(exclude_hint(result, o.dataset, sorted(failed_units[o.dataset])))
        elif o.state == SKIPPED:
            lines.append(f"SKIPPED {label}: {o.message}")
        elif o.state == PENDING:
            lines.append(f"{label}: " + (o.message if o.message else f"{o.done}/{o.total} done; other shards pending"))
    lines.append(f"outputs: {result.cache_root}")
    pending = any(o.state == PENDING for o in result.outcomes)
    refused = [o for o in result.outcomes if o.refused]
    if refused:
        # The resume command drops --force/--from, and a plain rerun would keep the refused stages' old outputs.
        lines.append(
            f"{len(refused)} forced stage(s) were left as they were (another prepare is running units of them or of "
            "their inputs): once it has finished, rerun this command with the same --force/--from"
        )
    redo = sorted({u for o in result.outcomes for u in o.inputs_to_redo})
    if redo and resume_cmd:
        # The same command would read the same unselected inputs again: the resume selects them too.
        resume_cmd = with_only_added(resume_cmd, redo)
        if any(o.force_kept for o in result.outcomes):
            lines.append(
                "forced stage(s) were left as they were (an input they read is damaged or not finished): once the "
                "line below has run, rerun this command with the same --force/--from"
            )
    theirs = sorted({u for o in result.outcomes for u in o.failed_shards})
    if theirs and resume_cmd:
        # This shard's rerun runs only its own units, and the dead shard's evidence is gone once it is rerun.
        resume_cmd = without_shard(resume_cmd)
    # A resume helps interrupted or failed units; a dataset that cannot be planned needs its config or data fixed.
    resumable = [o for o in result.outcomes if o.state in (FAILED, SKIPPED) and not o.refused and not o.unplanned]
    if resumable and resume_cmd:
        why = f"; it also runs {', '.join(redo)}, redoing only their damaged or missing units" if redo else ""
        if theirs:
            why += (
                f"; without --shard: failed unit(s) {first_few(theirs)} belong to other shards (taken over here from "
                "a dead shard), which a rerun of this shard would not run; outside the array job, whose SLURM "
                "variables would shard it again"
            )
        lines.append(f"to resume (finished units are kept{why}): {resume_cmd}")
    elif refused:
        return lines  # the busy-unit and shard lines below would advise a plain rerun
    elif (any(o.busy for o in result.outcomes) or (pending and not result.sharded)) and resume_cmd:
        # unsharded, a stage stays pending only because another prepare holds or redoes some of its units
        lines.append(
            "another prepare of the same cache keys is running some units; this run left them to it (nothing is "
            f"wrong). Once it has finished, a rerun finishes what is left: {resume_cmd}"
        )
    elif pending and resume_cmd:
        lines.append(
            "some stages wait for other shards: once those have finished, rerun each shard (every pass runs the stages "
            f"whose inputs are complete; --wait-shards SECONDS waits in the same pass instead): {resume_cmd}"
        )
    return lines
