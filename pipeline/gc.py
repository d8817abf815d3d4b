"""`python -m pipeline gc`: find, and with `--yes` delete, cache folders that no current config reaches.

A key folder is live when some composition plans that (dataset, stage) at that key: every mix of
`configs/mixes/*.yaml` composed with gc's own `key=value` overrides, and every `prepare` invocation recorded in the
cache root's history (`pipeline/history.py`: its mix and overrides as given), composed with today's configs in
the configs folder that prepare read, under the environment variables and working directory it had (all recorded
beside them), so a gc from another shell (another ENDO3R_RAW), folder (a relative source.root) or configs folder
(`endo3r prepare` under ENDO3R_CONFIGS) still reaches what it wrote. A recorded configs folder that is gone stops
the command (its keys cannot be known; restore it or delete the line), as a damaged history line does.
Everything else under a live (dataset, stage) folder is an old key (params, versions, inputs or weights changed
since) and can go. Conservative by construction: a dataset whose keys cannot be computed (its raw data or weights
are absent here) is left alone, a mix or recorded invocation that does not compose stops the command, and folders
of datasets or stages no config mentions are never touched. Deleting the history file (or lines of it) forgets
those invocations, so their folders become unreachable.

One exception to "keys unknown, keep everything": a generated dataset (its source makes its raw data, e.g. the
synthetic renderer) of which nothing is made yet (`RawNotReady` while the source lists no unit: its root does not
exist). Every key holds the raw fingerprint (each file's path, size and mtime), and files rendered later get new
mtimes, so no folder can be that composition's: it reaches nothing of the dataset, and the folders are judged by
the other compositions alone (an orphaned key beside a recorded prepare's goes; with no other composition planning
the dataset, nothing of it is touched). A generated root that is partly made stays kept: the next prepare reuses the
outputs of its made units from the older folders (pipeline/reuse.py). A real raw root that is missing (a plain
FileNotFoundError) stays kept too: it may be a disk not mounted here or another machine's path, whose keys come
back unchanged with it, and what it cached took hours. The one cost: a generated root on a disk that is not mounted
reads as never rendered; its folders can then go where another composition reaches the stage, and one prepare
makes them again.

Deleting goes by the writers' lock protocol (`pipeline/units.py`): each key folder is removed holding its stage
lock exclusive (so no unit can be claimed or the folder promoted meanwhile), its run lock and every unit lock of
the key exclusive, taken without waiting; a folder whose stage lock, run lock or any unit lock another process
holds (a prepare computing a unit there, or working on the key at all: between two units, before the promotion,
in an earlier stage, reading it as a finished input; another key's prepare linking files out of it) is left alone
and reported. Lock files (and the units' started markers beside them) are unlinked only while gc holds them, and
only once neither the key's finished nor its partial folder is left; `store.folder_lock` re-checks the name after
locking, so a process that waited on an unlinked file locks afresh. `gc` without `--yes` takes no lock at all.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import DatasetConfig, PrepareConfig, compose
from pipeline.history import compose_invocation, history_path, read_history, strip_mix
from pipeline.keys import HASH_CACHE_NAME, FileHashCache
from pipeline.plan import RawNotReady, StagePlan, plan_dataset
from pipeline.reuse import newest_first
from pipeline.store import (
    KEY_NAME,
    LOCK_SUFFIX,
    MANIFEST_NAME,
    PARTIAL_SUFFIX,
    TRASH_PREFIX,
    first_few,
    is_current,
    lock_path,
    read_json,
    remove_tree,
)
from pipeline.units import UnitLocks, clear_stale_markers, release, try_claim

STAGE_LOCK_WAIT_S = 2.0
"""How long gc waits for unit claimers holding a stage lock shared (they hold it for milliseconds) to let go."""


@dataclass
class Garbage:
    """What `find_garbage` found."""

    folders: list[Path] = field(default_factory=list)
    """Key folders (finished or partial) no mix reaches, and `.trash-*` leftovers of interrupted deletions."""
    skipped: list[str] = field(default_factory=list)
    """Datasets with cache folders left alone because their current keys could not be computed, with the reason."""
    unmade: list[str] = field(default_factory=list)
    """Datasets with cache folders that some composition reaches nothing of, their generated raw data not being made
    at all (see the module docstring), as `<dataset> (<composition>: <what is missing>)`, sorted."""
    uncached: list[str] = field(default_factory=list)
    """Datasets whose keys could not be computed either but that have nothing under the cache root (nothing to
    keep or delete, so no reason is worth printing), sorted."""
    history: Path | None = None
    """The history file of recorded `prepare` invocations that was read (None: no cache root was composed)."""
    invocations: list[str] = field(default_factory=list)
    """Recorded invocations whose keys were kept, as `line N: mix=<m> k=v ... (<UTC time>; env ...; cwd ...)`."""
    reusable: list[Path] = field(default_factory=list)
    """Older key folders kept because the stage is not finished at a reached key: the newest finished folder of
    another key, whose units with unchanged inputs the next prepare takes instead of running them (pipeline/reuse.py);
    it goes once that key is finished."""

    def bytes(self) -> int:
        """Bytes deleting the folders frees: a file hard-linked from elsewhere (a unit a newer key reused, see
        pipeline/reuse.py) keeps its data until its last link goes, so it counts only if all its links are here."""
        links: dict[tuple[int, int], list[int]] = {}  # (device, inode) -> [links found here, st_nlink, size]
        for folder in self.folders:
            for p in folder.rglob("*"):
                try:
                    st = p.lstat()
                except FileNotFoundError:
                    continue
                if not p.is_symlink() and p.is_file():
                    entry = links.setdefault((st.st_dev, st.st_ino), [0, st.st_nlink, st.st_size])
                    entry[0] += 1
        return sum(size for here, nlink, size in links.values() if here >= nlink)


def _compositions(configs_dir: Path, overrides: list[str]) -> tuple[list[tuple[str, PrepareConfig]], Garbage]:
    """(label, composed config) of every mix and every recorded invocation, all at one cache root.

    Raises:
        ValueError: a mix or a recorded invocation does not compose, or the history file is damaged.
    """
    out = [
        (f"mix {m}", compose(configs_dir, [*overrides, f"mix={m}"]))
        for m in sorted(p.stem for p in (configs_dir / "mixes").glob("*.yaml"))
    ]
    root = out[0][1].cache_root if out else compose(configs_dir, overrides).cache_root
    path = history_path(root)
    found = Garbage(history=path)
    for inv in read_history(root):
        try:
            cfg, _ = compose_invocation(inv, configs_dir, root)
        except ValueError as e:
            raise ValueError(f"{e}; gc deletes nothing until then") from e
        out.append((f"recorded invocation line {inv.line}", cfg))
        context = f"; {inv.context()}" if inv.context() else ""
        found.invocations.append(f"line {inv.line}: {inv.describe()} ({inv.time or 'no time'}{context})")
    return out, found


def find_garbage(configs_dir: Path | str, overrides: list[str] | None = None) -> Garbage:
    """Unreachable key folders for every mix in `<configs_dir>/mixes/` and every recorded `prepare` invocation
    (see the module docstring).

    Args:
        configs_dir: the configs folder.
        overrides: gc's own `key=value` overrides (e.g. `cache_root=`), applied to the plain mix compositions;
            recorded invocations are composed with their own overrides only.

    Raises:
        ValueError: a mix or a recorded invocation does not compose, or the history file is damaged (then nothing
            can be called unreachable safely).
    """
    configs_dir = Path(configs_dir)
    comps, out = _compositions(configs_dir, strip_mix(list(overrides or [])))
    live: dict[Path, set[str]] = {}
    reusable: set[Path] = set()
    skipped: dict[str, str] = {}
    unmade: dict[str, str] = {}
    uncached: set[str] = set()
    for label, cfg in comps:
        hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=True)
        for name, ds in cfg.datasets.items():
            try:
                dplan = plan_dataset(cfg, ds, hashes)
            except Exception as err:  # noqa: BLE001 - unknown keys: keep everything of this dataset
                if not _has_cache_folders(cfg.cache_root / name):
                    uncached.add(name)  # e.g. a dataset of the hybrid mix whose raw data is not on this machine
                elif isinstance(err, RawNotReady) and _nothing_made(cfg, ds):
                    unmade.setdefault(name, f"{label}: {err}")
                else:
                    why = f"{label}: {type(err).__name__}: {err}"
                    if isinstance(err, RawNotReady):
                        why += "; part of it is made: the next prepare reuses those units"
                    skipped.setdefault(name, why)
                continue
            can_reuse: set[str] = set()  # stages whose units keep their digests where their inputs did
            for s, plan in dplan.stages.items():
                live.setdefault(plan.dirs.root, set()).update({plan.dirs.key16, plan.dirs.partial.name})
                if (plan.dirs.final / MANIFEST_NAME).is_file():
                    can_reuse.add(s)
                elif all(u in can_reuse for u in plan.upstream):  # an input of other params: no digest is kept
                    donors = _reuse_donors(plan)
                    if donors:
                        reusable.update(donors)
                        can_reuse.add(s)
    out.reusable = sorted(p for p in reusable if p.name not in live.get(p.parent, set()))
    for p in out.reusable:
        live.setdefault(p.parent, set()).add(p.name)
    out.skipped = [f"{k} ({v})" for k, v in sorted(skipped.items())]
    out.unmade = [f"{k} ({v})" for k, v in sorted(unmade.items()) if k not in skipped]
    out.uncached = sorted(uncached - set(skipped))
    for root, names in sorted(live.items()):
        if root.parent.name in skipped or not root.is_dir():
            continue
        out.folders += sorted(
            root / e.name for e in os.scandir(root) if e.is_dir() and not e.name.startswith(".") and e.name not in names
        )
        out.folders += _trash(root)
    return out


def _reuse_donors(plan: StagePlan) -> list[Path]:
    """The folders of other keys a prepare of the stage (not finished at its key) could reuse units from: the newest
    finished one and the newest partial one (an interrupted run's intact units) of the same version, params and
    weights (only raw data or inputs changed, so units with unchanged inputs keep their digests; see
    pipeline/reuse.py). Kept until that prepare has run."""
    dirs = plan.dirs
    same = ("stage", "version", "params", "hashed_files", "code")
    want = {k: plan.key_info().get(k) for k in same}
    out = []
    for partial in (False, True):
        names = [n for n in dirs.other_keys() if n.endswith(PARTIAL_SUFFIX) == partial]
        # the order `reuse.find_donors` tries them in, so the one kept is the one a prepare would take from
        for name in newest_first(dirs.root, names, None if partial else MANIFEST_NAME):
            folder = dirs.root / name
            try:
                info = read_json(folder / KEY_NAME)
            except (OSError, ValueError):
                continue
            if isinstance(info, dict) and {k: info.get(k) for k in same} == want:
                out.append(folder)
                break
    return out


def _nothing_made(cfg: PrepareConfig, ds: DatasetConfig) -> bool:
    """Whether a source whose raw data is still to be made (`RawNotReady`) has none of it: it lists no unit, or
    cannot list any because its root does not exist. Anything else it raises counts as "some of it is made" (keep)."""
    try:
        return not cfg.registry.make_source(ds.name, ds.source).units()
    except FileNotFoundError:
        return True
    except Exception:  # noqa: BLE001 - unreadable, e.g. a half-written file: keep the dataset's folders
        return False


def _has_cache_folders(folder: Path) -> bool:
    """Whether a dataset's cache folder holds any stage folder (lock files and hidden entries do not count)."""
    if not folder.is_dir():
        return False
    return any(e.is_dir() and not e.name.startswith(".") for e in os.scandir(folder))


def _trash(root: Path) -> list[Path]:
    """Leftovers of a `remove_tree` that was killed between its rename and its rmtree: in the stage folder and in
    its key folders (where unit folders are removed), never anything else."""
    found = []
    for e in os.scandir(root):
        if e.is_dir() and e.name.startswith(TRASH_PREFIX):
            found.append(Path(e.path))
        elif e.is_dir() and not e.name.startswith("."):
            found += [Path(u.path) for u in os.scandir(e.path) if u.is_dir() and u.name.startswith(TRASH_PREFIX)]
    return sorted(found)


@dataclass
class Deleted:
    """What `delete` did."""

    folders: list[Path] = field(default_factory=list)
    """The folders it deleted."""
    in_use: list[str] = field(default_factory=list)
    """Folders it left alone because another process holds their lock or units, as `<folder> (<who holds what>)`."""


def delete(garbage: Garbage) -> Deleted:
    """Delete the found folders that no other process is using (see the module docstring).

    Each vanishes from its name at once (`remove_tree`); the lock files of a key go once both its folders are gone.
    """
    out = Deleted()
    for folder in garbage.folders:
        if folder.name.startswith(TRASH_PREFIX):
            shutil.rmtree(folder, ignore_errors=True)  # already out of every final name
            out.folders.append(folder)
            continue
        busy = _delete_key_folder(folder)
        if busy:
            out.in_use.append(f"{folder} ({busy})")
        else:
            out.folders.append(folder)
    return out


def _delete_key_folder(folder: Path) -> str:
    """Remove one key folder (finished or partial) under its locks, held without waiting.

    Returns:
        "" when it was removed (or was already gone), else what another process holds (nothing was touched).
    """
    key16 = folder.name.removesuffix(PARTIAL_SUFFIX)
    locks = UnitLocks(lock_path(folder.parent, key16))
    # unit claimers hold the stage lock shared for a moment only: a short wait for them is worth it (a promoter
    # holding it exclusive ends the wait); `try_claim` locks the file the name has now, should another gc unlink it
    stage_fd = try_claim(locks.stage, wait_readers_s=STAGE_LOCK_WAIT_S)
    if stage_fd is None:
        return f"another process holds its stage lock {locks.stage} (a prepare claiming or promoting)"
    held: dict[Path, int] = {}
    try:
        # A prepare holds the run lock shared from planning the key to its end (`units.hold_run`): the only lock
        # it holds between two units or while another stage runs, when the unit and stage locks are all free.
        run_fd = try_claim(locks.run)
        if run_fd is None:
            return f"a prepare or a training is using this key: {locks.run} is held"
        held[locks.run] = run_fd
        unit_files = sorted(locks.folder.glob(f"*{LOCK_SUFFIX}")) if locks.folder.is_dir() else []
        busy = []
        for path in unit_files:
            fd = try_claim(path)
            if fd is None:
                busy.append(path.name.removesuffix(LOCK_SUFFIX))
            else:
                held[path] = fd
        if busy:
            return f"another process holds {len(busy)} of its unit(s): {first_few(busy)}"
        remove_tree(folder)
        if not (folder.parent / key16).exists() and not (folder.parent / f"{key16}{PARTIAL_SUFFIX}").exists():
            _unlink_held(held, locks, stage_fd)
        return ""
    finally:
        for fd in held.values():
            release(fd)
        release(stage_fd)


def _unlink_held(held: dict[Path, int], locks: UnitLocks, stage_fd: int) -> None:
    """Unlink the lock files of a deleted key, each only if the descriptor gc holds locked is still that file."""
    for path, fd in held.items():
        if is_current(fd, path):
            path.unlink(missing_ok=True)
    # Every unit lock is held here, so no unit runs: its started markers (a unit whose process died) are stale.
    clear_stale_markers(locks)
    try:
        locks.folder.rmdir()
    except OSError:  # missing, or a reader created a unit lock file meanwhile: leave it (empty files, harmless)
        pass
    if is_current(stage_fd, locks.stage):
        locks.stage.unlink(missing_ok=True)
