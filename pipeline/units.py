"""Running one unit: claim it, wipe its folder, call the stage's function, record its files (also in workers).

Two plain `prepare`s of one key may run at once (a user starting the same command twice, two mixes sharing a
dataset). They share the stage's `.partial` folder, so each unit is claimed with an exclusive `flock` on its own lock
file, `<cache_root>/.locks/<dataset>/<stage>/<key16>.units/<unit>.lock` (beside the stage's lock file, outside the
stage folder so it never moves when partial is renamed to final). The claim is held from before the unit's folder is
cleared until its record is written; a unit claimed by another process is skipped (`BUSY`) and left to it. Claims
are taken while holding the stage lock shared, and the finaliser holds it exclusive while it checks that no unit is
claimed and renames the folder, so no unit can start writing into a folder that is being promoted. The kernel
drops a claim when its holder dies, so SIGKILL never leaves a stale lock.

A task may carry a donor (pipeline/reuse.py): the same unit of an older key with the same input digest. Under the
same claim its files are then hard-linked (or copied, to a temporary name first) into the empty unit folder, checked
against the donor's record, and the record written last, exactly as for a unit that ran: a crash midway leaves the
unit without a record, i.e. not done. The donor's folder is only read, with the donor unit's own claim held.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import shutil
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.keys import canonical_json
from pipeline.manifest import UnitRecord, check_record, check_unit_files, collect_unit_files, record_path
from pipeline.stage import RAW, StageSpec, UnitContext, UpstreamUnit, load_registry
from pipeline.store import FAILED_DIR, LOCK_SUFFIX, atomic_write, fsync_dir, write_json_atomic

log = logging.getLogger(__name__)

# How a unit task ended (UnitResult.status).
RAN = "ran"
"""run_unit was called (the unit succeeded or failed)."""
FOUND = "found"
"""Another process finished the unit after this run scanned the folder; its record is taken as it is."""
BUSY = "busy"
"""Another process holds the unit's lock: it is running it now."""
GONE = "gone"
"""The partial folder no longer exists (another process promoted or removed it): nothing was written."""
REUSED = "reused"
"""The unit's files were hard-linked (or copied) from an older key's folder with the same input digest."""

UNIT_LOCKS_SUFFIX = ".units"
_NO_LOCK_SUPPORT = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS)


@dataclass(frozen=True)
class UnitLocks:
    """Where the locks of one (dataset, stage, key) live; picklable, so it travels with a task to a worker."""

    stage: Path
    """The stage's lock file (`StageDirs.lock`): held shared while claiming a unit, exclusive while promoting."""

    @property
    def folder(self) -> Path:
        """The folder of the per-unit lock files: the stage lock's name with `.units` for `.lock`."""
        return self.stage.with_name(self.stage.name.removesuffix(LOCK_SUFFIX) + UNIT_LOCKS_SUFFIX)

    def unit(self, unit: str) -> Path:
        """The lock file of one unit."""
        return self.folder / f"{unit}{LOCK_SUFFIX}"


def _open_lock_file(path: Path) -> int:
    path.parent.mkdir(parents=True, exist_ok=True)
    return os.open(path, os.O_RDWR | os.O_CREAT, 0o644)


def try_claim(path: Path) -> int | None:
    """Take an exclusive, non-blocking flock on `path`.

    Returns:
        The open descriptor holding the lock (close it to release), or None when another holder has it. A
        filesystem without lock support gets a warning and the descriptor unlocked, as `store.folder_lock` does.
    """
    fd = _open_lock_file(path)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    except OSError as e:
        if e.errno not in _NO_LOCK_SUPPORT:
            os.close(fd)
            raise
        log.warning("%s: the filesystem refuses file locks (%s); concurrent prepares are not serialised", path, e)
    return fd


def release(fd: int | None) -> None:
    """Release a claim from `try_claim` (closing the descriptor drops the flock)."""
    if fd is not None:
        os.close(fd)


@contextlib.contextmanager
def shared_lock(path: Path) -> Iterator[None]:
    """Hold a shared flock on `path` for the block (many claimers at once; excludes `store.folder_lock`)."""
    fd = _open_lock_file(path)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)
        except OSError as e:
            if e.errno not in _NO_LOCK_SUPPORT:
                raise
            log.warning("%s: the filesystem refuses file locks (%s); concurrent prepares are not serialised", path, e)
        yield
    finally:
        os.close(fd)


def claimed_elsewhere(locks: UnitLocks, units: list[str]) -> list[str]:
    """Units whose lock another holder has now (each is taken and released at once; call it under the stage lock
    held exclusive, so no new claim can start meanwhile)."""
    busy = []
    for u in units:
        if not locks.unit(u).exists():  # never claimed by anyone: nothing to probe
            continue
        fd = try_claim(locks.unit(u))
        if fd is None:
            busy.append(u)
        release(fd)
    return busy


@dataclass(frozen=True)
class Donor:
    """A finished unit of an older key of the same (dataset, stage) with the same input digest (see pipeline/reuse.py).

    Picklable, so it travels with a task to a worker.
    """

    folder: Path
    """The older key's stage folder (finished or partial) holding `<unit>/` and the record."""
    record: UnitRecord
    """Its record there (checked when found: sizes, and sha256 under --verify)."""
    lock: Path
    """The unit's lock file of that key: held while linking, so no process redoes it there meanwhile."""
    finished: bool
    """Whether `folder` is a finished (manifest) folder rather than a partial one."""


@dataclass
class UnitTask:
    """Everything needed to run one unit; picklable, so it can go to a worker process."""

    spec: StageSpec | None
    """The stage; None when `spec_ref` names it (a spec may hold lambdas, which do not pickle)."""
    dataset: str
    """Dataset name."""
    unit: str
    """Unit id."""
    params: Any
    """Resolved Params."""
    runtime: Any
    """Resolved Runtime."""
    partial: Path
    """The stage's .partial folder."""
    source: Any
    """The raw Source when the stage reads "raw", else None."""
    upstream: dict[str, UpstreamUnit]
    """Upstream stage name -> its finished files for this unit."""
    spec_ref: tuple[str, str] | None = None
    """(registry module, stage name): how a worker process finds the spec by importing the registry."""
    locks: UnitLocks | None = None
    """The stage's locks; None runs the unit unclaimed (a caller that knows it is alone)."""
    progress: bool = True
    """Whether the unit may show progress bars (PrepareConfig.progress; runtime only, never keyed)."""
    digest: str | None = None
    """The unit's input digest (`keys.unit_digest`), written into its record; None writes a record without one."""
    donor: Donor | None = None
    """An older key's unit with the same digest to link instead of running; None runs the unit."""
    verify: bool = False
    """--verify: an existing record here and a donor's linked files are checked by sha256, not only by size."""

    def resolve_spec(self) -> StageSpec:
        """The spec, importing the registry module when it was sent by reference."""
        if self.spec is not None:
            return self.spec
        module, name = self.spec_ref
        stages = load_registry(module).STAGES
        if name not in stages:  # the registry changed on disk since the run started
            raise ValueError(f"registry {module!r} has no stage {name!r} (its stages: {sorted(stages)})")
        return stages[name]


@dataclass
class UnitResult:
    """How one unit went."""

    unit: str
    """Unit id."""
    record: UnitRecord | None
    """Its record on success (or the record another process wrote, status FOUND)."""
    error: str | None
    """One-line error on failure."""
    status: str = RAN
    """RAN, REUSED, FOUND, BUSY or GONE (see the module constants)."""


def failed_path(partial: Path, unit: str) -> Path:
    """Where a unit's failure report goes."""
    return partial / FAILED_DIR / f"{unit}.json"


def write_failure(partial: Path, unit: str, error: str, tb: str) -> None:
    """Write `failed/<unit>.json` (error and traceback)."""
    write_json_atomic(failed_path(partial, unit), {"unit": unit, "error": error, "traceback": tb})


def _intact_record(task: UnitTask) -> UnitRecord | None:
    """The unit's record if one is there and its files match it (sha256 under --verify); a bad one is dropped (the
    caller holds the claim, so redoing the unit is its job now)."""
    rec, reason = check_record(task.partial, task.unit, rehash=task.verify)
    if reason is None:
        return rec
    log.warning("unit %s: %s; redoing it", task.unit, reason)
    record_path(task.partial, task.unit).unlink(missing_ok=True)
    return None


def _claim(task: UnitTask) -> tuple[str | None, int | None, UnitRecord | None]:
    """Claim the unit and give it an empty folder, under the stage lock held shared.

    Returns:
        (status or None to run it, descriptor holding the claim, record found).
    """
    out_dir = task.partial / task.unit
    if task.locks is None:
        fd = None
    else:
        with shared_lock(task.locks.stage):
            if not task.partial.is_dir():
                return GONE, None, None
            fd = try_claim(task.locks.unit(task.unit))
            if fd is None:
                return BUSY, None, None
            try:
                rec = _intact_record(task)
                if rec is not None:
                    release(fd)
                    return FOUND, None, rec
                _fresh_dir(out_dir, parents=False)
            except BaseException:
                release(fd)
                raise
        return None, fd, None
    _fresh_dir(out_dir, parents=True)
    return None, fd, None


def _fresh_dir(out_dir: Path, parents: bool) -> None:
    # Whatever an earlier, interrupted attempt left here is garbage: it has no record. Without parents=True the
    # partial folder is never recreated here once another process has renamed it.
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=parents)


_COPY_INSTEAD = (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.EOPNOTSUPP, errno.ENOTSUP)
"""os.link errors that mean "no hard link here" (another filesystem, no link support, too many links): copy."""


def _link_or_copy(src: Path, dst: Path) -> None:
    """Give `dst` the content of `src`: a hard link (no bytes copied, and the data outlives a gc of the old folder),
    else a copy written to a temporary name and renamed, so no half-copied file ever has the final name."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError as e:
        if e.errno not in _COPY_INSTEAD:
            raise
        with atomic_write(dst) as tmp:
            shutil.copyfile(src, tmp)


def _adopt(task: UnitTask, out_dir: Path) -> UnitRecord | None:
    """Fill the claimed, empty `out_dir` with the donor's files and return the unit's record (not written yet).

    The donor's folder is only read: its unit is claimed (non-blocking: a process redoing it there means it is not
    reused) so it cannot be wiped while the links are made, and every linked file is then checked against the
    donor's record (sizes; sha256 under --verify), which catches a folder demoted, gc'd or damaged meanwhile.

    Returns:
        The record (the donor's files and info, this task's digest), or None (logged) when the donor cannot be
        used; `out_dir` may then hold some links, which the caller wipes before running the unit.
    """
    donor = task.donor
    src = donor.folder / task.unit
    try:
        fd = try_claim(donor.lock)
        if fd is None:
            log.info("unit %s: %s holds it in another process; running it instead", task.unit, donor.folder.name)
            return None
        try:
            reason = check_unit_files(donor.record, src)
            if reason is None:
                for f in donor.record.files:
                    _link_or_copy(src / f.path, out_dir / f.path)
        finally:
            release(fd)
        if reason is None:
            reason = check_unit_files(donor.record, out_dir, rehash=task.verify)
    except OSError as e:
        reason = f"{type(e).__name__}: {e}"
    if reason is not None:
        log.warning("unit %s: not reusing it from %s (%s); running it instead", task.unit, donor.folder, reason)
        return None
    # The links' names must be durable before the record vouches for them (the data already is: the donor's was).
    for folder in sorted({(out_dir / f.path).parent for f in donor.record.files} | {out_dir}):
        fsync_dir(folder)
    return UnitRecord(id=task.unit, files=donor.record.files, info=donor.record.info, digest=task.digest)


def _write_record(task: UnitTask, record: UnitRecord) -> None:
    """Write the unit's record (which makes it done) and drop an old failure report."""
    write_json_atomic(record_path(task.partial, task.unit), record.to_dict())
    failed = failed_path(task.partial, task.unit)
    if failed.exists():
        failed.unlink()


def execute_unit(task: UnitTask) -> UnitResult:
    """Claim one unit, run it into `<partial>/<unit>/` and write its record; a failure writes `failed/<unit>.json`.

    Never raises for an error of the unit itself, so one bad unit does not stop the others. A unit another process
    holds (BUSY), has finished meanwhile (FOUND) or whose folder was promoted meanwhile (GONE) is not run. A task
    with a donor takes the donor's files instead (REUSED), under the same claim; if that fails the unit runs.
    """
    out_dir = task.partial / task.unit
    fd = None
    try:
        status, fd, found = _claim(task)
        if status is not None:
            return UnitResult(unit=task.unit, record=found, error=None, status=status)
        if task.donor is not None:
            record = _adopt(task, out_dir)
            if record is not None:
                _write_record(task, record)
                return UnitResult(unit=task.unit, record=record, error=None, status=REUSED)
            _fresh_dir(out_dir, parents=False)
        spec = task.resolve_spec()
        inputs: dict[str, Any] = dict(task.upstream)
        if RAW in spec.inputs:
            inputs[RAW] = task.source.open(task.unit)
        ctx = UnitContext(
            dataset=task.dataset,
            unit=task.unit,
            params=task.params,
            runtime=task.runtime,
            out_dir=out_dir,
            inputs=inputs,
            log=logging.getLogger(f"pipeline.stage.{spec.name}"),
            progress=task.progress,
        )
        info = spec.run_unit(ctx)
        if info is None:
            info = {}
        if not isinstance(info, dict):
            raise TypeError(f"run_unit of stage {spec.name!r} must return a dict, got {type(info).__name__}")
        try:
            canonical_json(info)
        except (TypeError, ValueError) as e:
            raise ValueError(f"run_unit of stage {spec.name!r} returned info that is not plain JSON: {e}") from e
        record = UnitRecord(id=task.unit, files=collect_unit_files(out_dir), info=info, digest=task.digest)
        _write_record(task, record)
        return UnitResult(unit=task.unit, record=record, error=None)
    except Exception as e:  # noqa: BLE001 - the unit's error is reported, the other units go on
        error = f"{type(e).__name__}: {e}"
        if task.partial.is_dir():  # a folder another process promoted meanwhile is not recreated for a report
            write_failure(task.partial, task.unit, error, traceback.format_exc())
        return UnitResult(unit=task.unit, record=None, error=error)
    finally:
        release(fd)  # after the record: until then no other process may clear or promote this unit
