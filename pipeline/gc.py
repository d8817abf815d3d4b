"""`python -m pipeline gc`: find, and with `--yes` delete, cache folders that no current config reaches.

A key folder is live when some composition plans that (dataset, stage) at that key: every mix of
`configs/mixes/*.yaml` composed with gc's own `key=value` overrides, and every `prepare` invocation recorded in the
cache root's history (`pipeline/history.py`: its mix and overrides as given), composed with today's configs under
the environment variables and working directory that prepare had (recorded beside them), so a gc from another
shell (another ENDO3R_RAW) or folder (a relative source.root) still reaches what it wrote.
Everything else under a live (dataset, stage) folder is an old key (params, versions, inputs or weights changed
since) and can go. Conservative by construction: a dataset whose keys cannot be computed (its raw data or weights
are absent here) is left alone, a mix or recorded invocation that does not compose stops the command, and folders
of datasets or stages no config mentions are never touched. Deleting the history file (or lines of it) forgets
those invocations, so their folders become unreachable.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import PrepareConfig, compose
from pipeline.history import compose_invocation, history_path, read_history, strip_mix
from pipeline.keys import HASH_CACHE_NAME, FileHashCache
from pipeline.plan import plan_dataset
from pipeline.store import PARTIAL_SUFFIX, TRASH_PREFIX, lock_path, remove_tree
from pipeline.units import UnitLocks


@dataclass
class Garbage:
    """What `find_garbage` found."""

    folders: list[Path] = field(default_factory=list)
    """Key folders (finished or partial) no mix reaches, and `.trash-*` leftovers of interrupted deletions."""
    skipped: list[str] = field(default_factory=list)
    """Datasets with cache folders left alone because their current keys could not be computed, with the reason."""
    uncached: list[str] = field(default_factory=list)
    """Datasets whose keys could not be computed either but that have nothing under the cache root (nothing to
    keep or delete, so no reason is worth printing), sorted."""
    history: Path | None = None
    """The history file of recorded `prepare` invocations that was read (None: no cache root was composed)."""
    invocations: list[str] = field(default_factory=list)
    """Recorded invocations whose keys were kept, as `line N: mix=<m> k=v ... (<UTC time>; env ...; cwd ...)`."""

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
            raise ValueError(f"{e} (what it prepared then counts as unreachable)") from e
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
    skipped: dict[str, str] = {}
    uncached: set[str] = set()
    for label, cfg in comps:
        hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=True)
        for name, ds in cfg.datasets.items():
            try:
                dplan = plan_dataset(cfg, ds, hashes)
            except Exception as err:  # noqa: BLE001 - unknown keys: keep everything of this dataset
                if _has_cache_folders(cfg.cache_root / name):
                    skipped.setdefault(name, f"{label}: {type(err).__name__}: {err}")
                else:  # e.g. a dataset of the hybrid mix whose raw data is not on this machine: nothing to keep
                    uncached.add(name)
                continue
            for plan in dplan.stages.values():
                live.setdefault(plan.dirs.root, set()).update({plan.dirs.key16, plan.dirs.partial.name})
    out.skipped = [f"{k} ({v})" for k, v in sorted(skipped.items())]
    out.uncached = sorted(uncached - set(skipped))
    for root, names in sorted(live.items()):
        if root.parent.name in skipped or not root.is_dir():
            continue
        out.folders += sorted(
            root / e.name for e in os.scandir(root) if e.is_dir() and not e.name.startswith(".") and e.name not in names
        )
        out.folders += _trash(root)
    return out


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


def delete(garbage: Garbage) -> None:
    """Delete the found folders (each vanishes from its name at once, see `remove_tree`)."""
    for folder in garbage.folders:
        if folder.name.startswith(TRASH_PREFIX):
            shutil.rmtree(folder, ignore_errors=True)  # already out of every final name
            continue
        remove_tree(folder)
        stage_lock = lock_path(folder.parent, folder.name.removesuffix(PARTIAL_SUFFIX))
        shutil.rmtree(UnitLocks(stage_lock).folder, ignore_errors=True)  # its per-unit lock files
        stage_lock.unlink(missing_ok=True)
