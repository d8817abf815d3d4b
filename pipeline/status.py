"""`status`: a dataset x stage table of cached / partial k/n (failed: ... / damaged: ...) / stale / missing.

Writes nothing and takes no lock. A finished folder is checked as `prepare` checks it (`plan.final_damage`,
sizes only): one whose files no longer match their records shows as `partial k/n (damaged: ...)`, with a note
(`damage_notes`) naming the first damaged unit and the command that redoes the damaged units.

The table shows the keys of one composition (a mix plus overrides). A stage that is not cached there may still be
cached under the overrides of a recorded `prepare` (`pipeline/history.py`); `mark_recorded` finds the most recent
such invocation of the same mix, composed with today's configs and raw data (so a stage whose inputs changed
since that run is not called cached under it), and the table marks the cell with a footnote (`format_notes`)
instead of changing its state: the composition shown really is stale there.
"""

from __future__ import annotations

import logging
import os
import shlex
import socket
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import DatasetConfig, PrepareConfig
from pipeline.explain import key_changes, newest_key_info
from pipeline.history import Invocation, compose_invocation, invocations_of
from pipeline.keys import HASH_CACHE_NAME, FileHashCache
from pipeline.manifest import UnitRecord
from pipeline.plan import (
    DatasetPlan,
    PendingRaw,
    RawNotReady,
    StagePlan,
    exclusion_note,
    final_damage,
    finished_intact,
    foreign_manifest,
    plan_dataset,
    read_final,
    unplannable,
)
from pipeline.reuse import known_without_running, scan_records
from pipeline.store import FAILED_DIR, MANIFEST_NAME
from pipeline.units import StartedMarker, UnitLocks, held_by_writer, process_alive, read_started, started_units

log = logging.getLogger(__name__)

STALE_SHOWN = 2
"""Changes listed in a stale cell (against the newest folder of another key); the rest are counted."""


@dataclass
class StageStatus:
    """State of one (dataset, stage) in the cache."""

    dataset: str
    """Dataset name."""
    stage: str
    """Stage name."""
    state: str
    """cached / partial / stale / missing / error."""
    done: int = 0
    """Units with a record."""
    total: int = 0
    """Units of the dataset."""
    failed: list[str] = field(default_factory=list)
    """Units with a failure report."""
    key16: str = ""
    """Current key's folder name."""
    detail: str = ""
    """Error text, what is damaged, or why the stage is stale: what changed since the newest folder on disk of the
    same code keying (`strict_code` on or off as shown; of any keying where it has none), or since the folder of
    the recorded invocation it is cached under (`mark_recorded`, `reason_recorded`)."""
    reason_alike: bool = False
    """A stale stage: its reason compares with a key of the same code keying as the one shown."""
    reason_recorded: bool = False
    """A stale stage: its reason compares with the key of the recorded invocation it is `cached_under`."""
    cached_under: RecordedCache | None = None
    """The most recent recorded `prepare` of the mix under whose overrides this stage is cached (set by
    `mark_recorded`, only when it is not cached under the composition shown)."""
    plan: StagePlan | None = field(default=None, repr=False, compare=False)
    """The plan its state was read from (None when the dataset could not be planned)."""
    final_records: dict[str, UnitRecord] | None = field(default=None, repr=False, compare=False)
    """The records of its finished folder's manifest (None: no finished folder), as `stage_status` read them."""
    raw_pending: PendingRaw | None = None
    """The dataset's raw data `prepare` makes first (a synthetic root not rendered yet); None when it exists."""
    dataset_error: bool = False
    """The error is the dataset's (it could not be planned), the same for every stage: the cell points to one note
    (`dataset_notes`) instead of repeating it per column."""
    reusable: list[str] = field(default_factory=list)
    """A stale stage: the units a prepare would take from older key folders (unchanged input digest) instead of
    running them, where that is known without running anything (see `collect_status`; `reuse_notes`)."""
    excluded: list[str] = field(default_factory=list)
    """The units the dataset's `exclude` leaves out of every stage (set when it could be planned; `dataset_notes`)."""
    started: dict[str, StartedMarker] = field(default_factory=dict)
    """Unit -> its started marker, for the units of a partial folder that a `--workers 1` prepare started and that
    have no record: one running now, or one whose process died in it (`started_notes`, told apart by `claimed`)."""
    claimed: dict[str, bool | None] = field(default_factory=dict)
    """Unit of `started` -> whether a writer holds its claim now (a prepare is running it: `units.held_by_writer`,
    probed without waiting, as `units.crash_suspects` tells the two apart); None where it cannot be probed (a lock
    file this user cannot open): the note then goes by the marker's pid."""
    damaged: dict[str, str] = field(default_factory=dict)
    """Unit -> what is wrong with its files, for the units whose files no longer match their records (sizes; sha256
    too with `verify`; sorted by unit): of a finished folder (`plan.final_damage`; the stage then shows as partial),
    or recorded in the partial folder (`manifest.check_record`: not counted as done); see `damage_notes`."""
    unreadable: str = ""
    """Why its finished folder's manifest cannot be read (truncated, not JSON), else ""; the stage then shows as
    partial, counting the intact unit records beside the manifest (`damage_notes`)."""

    @property
    def cell(self) -> str:
        """Table cell text."""
        if self.state == "partial":
            text = f"partial {self.done}/{self.total}"
            if self.failed:
                text += f" (failed: {', '.join(self.failed)})"
            if self.detail:
                text += f" ({self.detail})"
            return text
        if self.state == "error":
            return "error (see note)" if self.dataset_error else f"error: {self.detail}"
        if self.state in ("missing", "stale") and self.detail:
            return f"{self.state} ({self.detail})"
        return self.state


@dataclass(frozen=True)
class RecordedCache:
    """A recorded `prepare` invocation under whose overrides a stage is cached."""

    invocation: Invocation
    """The history entry."""
    overrides: tuple[str, ...]
    """What `status` needs besides `mix=` to show that state: its overrides, plus `cache_root=` where its own one
    pointed elsewhere (a relative path from another working directory)."""
    latest: bool
    """Whether it is the mix's last recorded invocation (the one `status --last` shows)."""
    strict_code: bool = False
    """Whether its composition keys code (`strict_code`): a note says so where the table shown keys code otherwise,
    since the command that shows its state then lacks (or has) the table's `--strict-code`."""
    configs_dir: str | None = None
    """The configs folder its keys were composed from (`compose_invocation`), where that is not the one the table
    was composed from; None where it is the same (or not recorded): the command that shows its state must compose
    from it, or it shows other keys."""


def _names_in(folder, suffix: str = ".json") -> list[str]:
    if not folder.is_dir():
        return []
    return sorted(
        e.name[: -len(suffix)] for e in os.scandir(folder) if e.name.endswith(suffix) and not e.name.startswith(".")
    )


def _shorten(changes: list[str]) -> str:
    extra = len(changes) - STALE_SHOWN
    return "; ".join(changes[:STALE_SHOWN]) + (f"; +{extra} more" if extra > 0 else "")


def stage_status(plan: StagePlan, units: list[str], verify: bool = False) -> StageStatus:
    """Look at one (dataset, stage)'s folders: the sizes of finished outputs are checked (with `verify` their sha256
    too, as `prepare --verify` does: every file is read)."""
    st = StageStatus(
        dataset=plan.dataset,
        stage=plan.spec.name,
        state="missing",
        total=len(units),
        key16=plan.dirs.key16,
        plan=plan,
    )
    records, unreadable = read_final(plan)
    st.final_records = records
    if unreadable is not None:  # prepare reopens the folder and keeps the units whose own records are intact
        st.state, st.unreadable = "partial", unreadable
        if not foreign_manifest(plan):  # another key's manifest: every unit is redone (see run_stage)
            kept, _ = scan_records(plan.dirs.final, units, rehash=verify)
            st.done = len(kept)
        st.detail = f"damaged: {MANIFEST_NAME}"
        return st
    if records is not None:
        # prepare's own check of a finished folder (sizes only here), so status calls damaged what prepare redoes
        st.damaged = dict(sorted(final_damage(plan, records, units, rehash=verify).items()))
        if not st.damaged:
            st.state, st.done = "cached", len(units)
            return st
        st.state, st.done = "partial", len(units) - len(st.damaged)
        st.detail = "damaged: " + ", ".join(st.damaged)
        return st
    part = plan.dirs.partial
    if part.is_dir():
        unit_set = set(units)
        st.state = "partial"
        # checked as prepare's resume scan checks them: a record whose files do not match is redone, not done
        records, bad = scan_records(part, units, rehash=verify)
        have = set(records)
        st.done = len(have)
        st.failed = [u for u in _names_in(part / FAILED_DIR) if u in unit_set]
        st.damaged = dict(sorted(bad.items()))
        if st.damaged:
            st.detail = "damaged: " + ", ".join(st.damaged)
        locks = UnitLocks(plan.dirs.lock)
        for u in sorted(started_units(locks) & (unit_set - have)):  # one listing, then only the marked units are read
            marker = read_started(locks, u)
            if marker is not None:
                st.started[u] = marker
                try:
                    st.claimed[u] = held_by_writer(locks.unit(u))
                except OSError:
                    st.claimed[u] = None
        return st
    others = plan.dirs.other_keys()
    if others:
        st.state = "stale"
        keyed = plan.code is not None
        old = newest_key_info(plan.dirs.root, others, code_keyed=keyed)
        if old is not None:
            st.detail = _shorten(key_changes(old, plan.key_info()))
            st.reason_alike = ("code" in old) == keyed
    return st


def collect_status(cfg: PrepareConfig, verify: bool = False) -> list[StageStatus]:
    """Status of every (dataset, stage) of the mix (`verify`: finished outputs rehashed, see `stage_status`)."""
    hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=True)
    out = []
    for name, ds in cfg.datasets.items():
        try:
            dplan, blocked = _plan_what_plans(cfg, ds, hashes)
        except RawNotReady as e:  # made by the first prepare (a synthetic root): say so, it is no problem
            detail = f"not {e.pending.action} yet"
            out.extend(StageStatus(name, s, "missing", detail=detail, raw_pending=e.pending) for s in ds.stages)
            continue
        except FileNotFoundError as e:  # no raw data yet: nothing can be cached, which is not an error of the cache
            log.info("dataset %s: %s", name, e)
            out.extend(StageStatus(name, s, "missing", detail="no raw data") for s in ds.stages)
            continue
        except Exception as e:  # noqa: BLE001 - show the problem in the table, go on with the others
            why = f"{type(e).__name__}: {e}"
            out.extend(StageStatus(name, s, "error", detail=why, dataset_error=True) for s in ds.stages)
            continue
        known: dict[str, dict[str, UnitRecord]] = {}
        for s in ds.stages:
            if s in blocked:
                why = f"{type(blocked[s][1]).__name__}: {blocked[s][1]}"
                out.append(StageStatus(name, s, "error", detail=why, dataset_error=True, excluded=list(dplan.excluded)))
                continue
            st = stage_status(dplan.stages[s], dplan.units, verify)
            st.excluded = list(dplan.excluded)
            _count_reusable(st, dplan.units, known)
            out.append(st)
    return out


def _plan_what_plans(
    cfg: PrepareConfig, ds: DatasetConfig, hashes: FileHashCache
) -> tuple[DatasetPlan, dict[str, tuple[str, Exception]]]:
    """The dataset's plan, and the stages left out of it (`plan.unplannable`: a stage whose config planning refuses,
    such as a missing weights file, and those reading it; errors of their own, the other stages shown as they are).

    Which stages cannot be planned is only asked once planning every stage failed, as the runner asks it: a healthy
    dataset is planned once, its weights files hashed once.

    Raises:
        What planning the stages that can be planned raises (no raw data, bad raw data, ...); the first error as it
        is where no stage's config is to blame.
    """
    try:
        return plan_dataset(cfg, ds, hashes), {}
    except Exception:
        blocked = unplannable(cfg, ds, hashes)
        if not blocked:
            raise
    # with every stage blocked this still lists the units: missing raw data is then what the table says
    return plan_dataset(cfg, ds, hashes, stages=[s for s in ds.stages if s not in blocked]), blocked


def _count_reusable(st: StageStatus, units: list[str], known: dict[str, dict[str, UnitRecord]]) -> None:
    """Fill `st.reusable` for a stale stage and note in `known` the records the stage would have without running.

    Cheap to know only where every upstream record of a unit is known: an upstream stage that is cached, stale
    with that unit reusable (its record would be the old one), or partial at its key (an interrupted run) with that
    unit's record intact there or reusable. The same records a dry run counts with (`reuse.known_without_running`).
    Reads manifests and records and stats files only.
    """
    plan = st.plan
    if plan is None:
        return
    if st.state == "cached":
        known[st.stage] = st.final_records or {}
    elif st.state == "stale" or (st.state == "partial" and st.final_records is None):
        # A damaged finished folder (partial too) is left out, as in the dry run: which units it keeps is only
        # known once the prepare has demoted it.
        records, donors = known_without_running(plan, units, known)
        if st.state == "stale":
            st.reusable = sorted(donors)
        known[st.stage] = {**records, **{u: d.record for u, d in donors.items()}}


def reuse_notes(rows: list[StageStatus]) -> list[str]:
    """One line per stale stage a prepare would partly reuse: how many units would be taken from older keys."""
    out = []
    for r in rows:
        if r.reusable:
            left = r.total - len(r.reusable)
            out.append(
                f"{r.stage}[{r.dataset}] is stale, but a prepare would reuse {len(r.reusable)} of {r.total} units "
                f"from older keys (their own inputs are unchanged) and run {left}"
            )
    return out


def damage_notes(rows: list[StageStatus], prepare_cmd: list[str]) -> list[str]:
    """One line per stage with damaged units (or an unreadable manifest): how many, the first one and what is wrong
    with it, and the prepare that redoes only those units (a damaged finished folder is reopened, its intact units
    kept; a partial folder's damaged records are redone with its missing units).

    Args:
        rows: the rows of `collect_status`.
        prepare_cmd: the `prepare` command with the overrides the rows were composed with, as arguments (e.g.
            `python -m pipeline prepare mix=synthetic`); `--datasets` and `--only` are added per stage.
    """
    out = []
    for r in rows:
        cmd = shlex.join([*prepare_cmd, "--datasets", r.dataset, "--only", r.stage])
        if r.unreadable:
            out.append(
                f"{r.stage}[{r.dataset}]: its finished folder's {r.unreadable}; to reopen it (the {r.done} unit(s) "
                f"whose own records are intact are kept): {cmd}"
            )
        if not r.damaged:
            continue
        first, why = next(iter(r.damaged.items()))
        finished = r.final_records is not None
        what, redo = ("finished", "to redo only those") if finished else ("recorded", "a prepare redoes them")
        out.append(
            f"{r.stage}[{r.dataset}]: {len(r.damaged)} of {r.total} {what} unit(s) damaged (first: unit {first}: "
            f"{why}); {redo}: {cmd}"
        )
    return out


def started_notes(rows: list[StageStatus]) -> list[str]:
    """One line per unit a `--workers 1` prepare started and did not finish (`StageStatus.started`)."""
    out = []
    for r in rows:
        for u, m in r.started.items():
            who = f"pid {m.pid}" if m.pid is not None else "a process"
            # The claim, not the pid, tells a running unit from a dead one: a pid may be reused, or another host's.
            # A free claim of another machine's unit proves nothing where the shared file system does not carry
            # locks between machines (as pipeline/shards.py assumes too): only a held one is believed there.
            held = r.claimed.get(u)
            if held is False and m.host != socket.gethostname():
                held = None
            alive = _alive_here(m.pid, m.host) if held is None else held
            why = "it holds the unit's claim" if held else f"{who} is alive"
            why_not = "nobody holds the unit's claim" if held is False else f"{who} is gone"
            if alive is None:  # another machine's process: only it can tell
                what = "a prepare running it now, or one that died in it (a segfault, an OOM kill); the next prepare"
                what += " runs it after the others, alone in a worker process"
            elif alive:
                what = f"a prepare running it now ({why})"
            else:
                what = f"the prepare died in it ({why_not}: a segfault, an OOM kill?); the next prepare runs it after "
                what += "the others, alone in a worker process"
            out.append(
                f"{r.stage}[{r.dataset}]: unit {u} was started by {who} on {m.host or '?'} at {m.started_utc or '?'} "
                f"and has no record: {what}"
            )
    return out


def _alive_here(pid: int | None, host: str | None) -> bool | None:
    """Whether process `pid` of machine `host` still runs, where this machine can tell (it is `host`); else None. A
    pid reused since by another process reads as alive: the note then says "running", which a rerun corrects."""
    if pid is None or host != socket.gethostname():
        return None
    return process_alive(pid)


def dataset_notes(rows: list[StageStatus]) -> list[str]:
    """One line per dataset that could not be planned (its error; per error where only some of its stages could
    not be: a missing weights file, and the stages reading that stage) or whose raw data the first `prepare` makes
    (what and where); then one per dataset with excluded units (how many, which)."""
    out: dict[str, list[str]] = {}
    excluded = {r.dataset: exclusion_note(r.dataset, r.excluded) for r in rows if r.excluded}
    for r in rows:
        if r.dataset in out:
            continue
        if r.raw_pending is not None:
            p = r.raw_pending
            out[r.dataset] = [f"dataset {r.dataset}: not {p.action} yet; prepare does that first: {p.description}"]
        elif r.dataset_error:
            mine = [x for x in rows if x.dataset == r.dataset]
            by_error: dict[str, list[str]] = {}
            for x in mine:
                if x.dataset_error:
                    by_error.setdefault(x.detail, []).append(x.stage)
            if sum(map(len, by_error.values())) == len(mine):
                out[r.dataset] = [f"dataset {r.dataset}: cannot be planned: {r.detail}"]
            else:  # a stage's config (and the stages reading it); the others were planned
                d = r.dataset
                out[d] = [f"dataset {d}: {', '.join(v)} cannot be planned: {why}" for why, v in by_error.items()]
    return [line for lines in out.values() for line in lines] + list(excluded.values())


def mark_recorded(cfg: PrepareConfig, rows: list[StageStatus], verify: bool = False) -> list[str]:
    """Mark the rows that are not cached under `cfg` but are under a recorded `prepare` of the same mix.

    Invocations are tried most recently recorded first and each row takes the first one that has its stage's key
    cached, composed today (today's configs, raw fingerprints and weights: a stage whose inputs changed since that
    run has another key now, so it is not marked). The row's state stays as it is; a stale row's detail then says
    what differs from that invocation's folder, unless that invocation keys code otherwise (`strict_code`) and the
    detail already compares with a folder keyed alike (a code edit is then named as such). Invocations are only
    planned while unmarked rows remain, and a dataset whose recorded config equals one already looked at (the
    shown one included) is not planned again.

    Args:
        cfg: the composition the rows were collected from (`collect_status`); its cache root holds the history.
        rows: its rows, changed in place (`cached_under`, `detail`).
        verify: a recorded folder counts as cached only with every file's sha256 matching its record (as the rows
            were checked with `collect_status(verify=True)`), not its size alone, so that `status --verify` following
            the note's command finds it cached too.

    Returns:
        One line per recorded invocation that could not be used (it no longer composes) or a damaged history.
    """
    pending = [r for r in rows if r.state != "cached"]
    if not pending:
        return []
    try:
        invocations = invocations_of(cfg.cache_root, cfg.mix)
    except ValueError as e:
        return [f"recorded prepare invocations not compared: {e}"]
    problems = []
    hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=True)
    # Same dataset config and code keying -> same keys: planning it again could not find anything new.
    looked_at: dict[str, list[tuple[bool, DatasetConfig]]] = {
        n: [(cfg.strict_code, d)] for n, d in cfg.datasets.items()
    }
    for i, inv in enumerate(invocations):
        if not pending:
            break
        try:
            rcfg, moved = compose_invocation(inv, cfg.configs_dir, cfg.cache_root)
        except ValueError as e:
            problems.append(str(e))
            continue
        extra = (f"cache_root={rcfg.cache_root}",) if moved else ()
        same_configs = Path(rcfg.configs_dir).resolve() == Path(cfg.configs_dir).resolve()
        found = RecordedCache(
            invocation=inv,
            overrides=(*inv.overrides, *extra),
            latest=i == 0,
            strict_code=rcfg.strict_code,
            configs_dir=None if same_configs else str(rcfg.configs_dir),
        )
        for name in dict.fromkeys(r.dataset for r in pending):
            ds = rcfg.datasets.get(name)
            seen = looked_at.setdefault(name, [])
            if ds is None or (rcfg.strict_code, ds) in seen:
                continue
            seen.append((rcfg.strict_code, ds))
            try:
                dplan = plan_dataset(rcfg, ds, hashes)
            except Exception as e:  # noqa: BLE001 - its raw data is gone or broken here: nothing is cached under it
                log.debug("recorded invocation line %d, dataset %s: %s", inv.line, name, e)
                continue
            for row in (r for r in pending if r.dataset == name):
                recorded = dplan.stages.get(row.stage)
                if recorded is None or not _cached_at(recorded, dplan.units, verify):
                    continue
                row.cached_under = found
                if row.state != "stale" or row.plan is None:
                    continue
                # against a prepare keyed otherwise (strict_code on / off) a code edit reads as that switch
                if (recorded.code is None) == (row.plan.code is None) or not row.reason_alike:
                    row.detail = _shorten(key_changes(recorded.key_info(), row.plan.key_info()))
                    row.reason_recorded = True
        pending = [r for r in pending if r.cached_under is None]
    return problems


def _cached_at(plan: StagePlan, units: list[str], verify: bool) -> bool:
    """`finished_intact`, with `verify` rehashing every file as `status --verify` checks the rows it shows."""
    if not verify:
        return finished_intact(plan, units)
    records, _ = read_final(plan)
    return records is not None and not final_damage(plan, records, units, rehash=True)


def _note_numbers(rows: list[StageStatus]) -> dict[int, int]:
    """History line -> footnote number, numbered in table order."""
    lines = dict.fromkeys(r.cached_under.invocation.line for r in rows if r.cached_under is not None)
    return {line: n for n, line in enumerate(lines, start=1)}


def format_table(rows: list[StageStatus]) -> str:
    """Dataset rows x stage columns (a stage a dataset does not use shows '-'); a cell cached under a recorded
    invocation's overrides ends in its footnote number, `[n]` (see `format_notes`)."""
    stages: list[str] = []
    for r in rows:
        if r.stage not in stages:
            stages.append(r.stage)
    datasets = list(dict.fromkeys(r.dataset for r in rows))
    numbers = _note_numbers(rows)
    cells = {
        (r.dataset, r.stage): r.cell + (f" [{numbers[r.cached_under.invocation.line]}]" if r.cached_under else "")
        for r in rows
    }
    header = ["dataset", *stages]
    body = [[d, *(cells.get((d, s), "-") for s in stages)] for d in datasets]
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]
    fmt = lambda row: "  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip()
    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *(fmt(r) for r in body)])


def format_notes(rows: list[StageStatus], status_cmd: list[str], strict_code: bool = False) -> list[str]:
    """The footnotes of `format_table`: per recorded invocation, when it was recorded, its overrides and the
    command that shows its state.

    That command keeps the flags of `status_cmd` and composes as `mark_recorded` composed the invocation: from its
    own configs folder where that differs (`--configs-dir` replaced), and with its own code keying, which is not the
    table's `--strict-code` where they differ: the note then says so, since with the table's keying the command
    would show keys that prepare never made (stale, not cached).

    Args:
        rows: the rows after `mark_recorded`.
        status_cmd: the command that runs `status` here, with the flags it was given (`--configs-dir`,
            `--datasets`, `--verify`) and without overrides (e.g. `python -m pipeline status`), as arguments.
        strict_code: whether the table's composition keys code (its `strict_code`).
    """
    numbers = _note_numbers(rows)
    out = []
    done: set[int] = set()
    for r in rows:
        if r.cached_under is None or r.cached_under.invocation.line in done:
            continue
        rec = r.cached_under
        inv = rec.invocation
        done.add(inv.line)
        overrides = shlex.join(inv.overrides) if inv.overrides else "none"
        when = inv.time or "at an unknown time"
        head = f"[{numbers[inv.line]}] cached under the overrides of the prepare recorded {when}"
        out.append(f"{head} (history line {inv.line}): {overrides}")
        cmd = shlex.join([*_with_configs(status_cmd, rec.configs_dir), f"mix={inv.mix}", *rec.overrides])
        keying = ""
        if rec.strict_code != strict_code:
            keying = (
                " (that prepare keyed code: strict_code on, unlike this table)"
                if rec.strict_code
                else " (that prepare keyed no code: without --strict-code, which would show keys it never made)"
            )
        out.append(f"    see that state{keying}: {cmd}" + ("   (or: --last)" if rec.latest else ""))
    return out


def _with_configs(status_cmd: list[str], configs_dir: str | None) -> list[str]:
    """`status_cmd` composing from `configs_dir` (None: as it is): its `--configs-dir` value replaced, or the flag
    added after the command word `status`."""
    if configs_dir is None:
        return list(status_cmd)
    if "--configs-dir" in status_cmd:
        i = status_cmd.index("--configs-dir") + 1
        return [*status_cmd[:i], configs_dir, *status_cmd[i + 1 :]]
    i = status_cmd.index("status") + 1
    return [*status_cmd[:i], "--configs-dir", configs_dir, *status_cmd[i:]]
