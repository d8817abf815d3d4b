"""`python -m pipeline gc`: find, and with `--yes` delete, cache folders that no current config reaches.

A key folder is live when some mix of `configs/mixes/*.yaml`, composed with the same `key=value` overrides,
plans that (dataset, stage) at that key. Everything else under a live (dataset, stage) folder is an old key
(params, versions, inputs or weights changed since) and can go. Conservative by construction: a dataset whose keys
cannot be computed (its raw data or weights are absent here) is left alone, a mix that does not compose stops the
command, and folders of datasets or stages no config mentions are never touched.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import compose
from pipeline.keys import HASH_CACHE_NAME, FileHashCache
from pipeline.plan import plan_dataset
from pipeline.store import PARTIAL_SUFFIX, TRASH_PREFIX, lock_path, remove_tree


@dataclass
class Garbage:
    """What `find_garbage` found."""

    folders: list[Path] = field(default_factory=list)
    """Key folders (finished or partial) no mix reaches, and `.trash-*` leftovers of interrupted deletions."""
    skipped: list[str] = field(default_factory=list)
    """Datasets left alone because their current keys could not be computed, with the reason."""

    def bytes(self) -> int:
        return sum(p.stat().st_size for f in self.folders for p in f.rglob("*") if p.is_file())


def find_garbage(config_dir: Path | str, overrides: list[str] | None = None) -> Garbage:
    """Unreachable key folders for every mix in `<config_dir>/mixes/` (see the module docstring).

    Raises:
        ValueError: a mix does not compose (then nothing can be called unreachable safely).
    """
    config_dir = Path(config_dir)
    overrides = [o for o in (overrides or []) if not o.startswith("mix=")]
    live: dict[Path, set[str]] = {}
    skipped: dict[str, str] = {}
    for mix in sorted(p.stem for p in (config_dir / "mixes").glob("*.yaml")):
        cfg = compose(config_dir, [*overrides, f"mix={mix}"])
        hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=True)
        for name, ds in cfg.datasets.items():
            try:
                dplan = plan_dataset(cfg, ds, hashes)
            except Exception as err:  # noqa: BLE001 - unknown keys: keep everything of this dataset
                skipped[name] = f"{type(err).__name__}: {err}"
                continue
            for plan in dplan.stages.values():
                live.setdefault(plan.dirs.root, set()).update({plan.dirs.key16, plan.dirs.partial.name})
    out = Garbage(skipped=[f"{k} ({v})" for k, v in sorted(skipped.items())])
    for root, names in sorted(live.items()):
        if root.parent.name in skipped or not root.is_dir():
            continue
        out.folders += sorted(
            root / e.name for e in os.scandir(root) if e.is_dir() and not e.name.startswith(".") and e.name not in names
        )
        out.folders += _trash(root)
    return out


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
        lock_path(folder.parent, folder.name.removesuffix(PARTIAL_SUFFIX)).unlink(missing_ok=True)
