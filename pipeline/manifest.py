"""Unit records and the stage manifest (the commit marker), and checking them against the files on disk."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pipeline.store import fsync_dir, read_json, sha256_file

MANIFEST_SCHEMA = 1


@dataclass(frozen=True)
class FileEntry:
    """One output file of a unit."""

    path: str
    """POSIX path relative to the unit's folder."""
    bytes: int
    """Size in bytes."""
    sha256: str
    """Hex sha256 of the content."""


@dataclass(frozen=True)
class UnitRecord:
    """What one finished unit produced (stored as `units/<id>.json`)."""

    id: str
    """Unit id."""
    files: tuple[FileEntry, ...]
    """Its files, sorted by path."""
    info: dict = field(default_factory=dict)
    """What `run_unit` returned."""

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {"id": self.id, "files": [asdict(f) for f in self.files], "info": self.info}

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> UnitRecord:
        """Parse a record; a malformed one raises ValueError naming `where`."""
        try:
            files = tuple(
                FileEntry(path=str(f["path"]), bytes=int(f["bytes"]), sha256=str(f["sha256"])) for f in d["files"]
            )
            return cls(id=str(d["id"]), files=files, info=dict(d.get("info", {})))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{where}: malformed unit record ({e!r})") from e


def collect_unit_files(unit_dir: Path, fsync: bool = True) -> tuple[FileEntry, ...]:
    """Hash every file a unit wrote (recursively), sorted by relative path.

    Args:
        unit_dir: the unit's output folder.
        fsync: flush each file, and each folder's entries (the files' names), to disk before its record can vouch
            for them; fsyncing a file alone does not make its name durable.
    """
    entries = []
    stack = [str(unit_dir)]
    base = str(unit_dir)
    while stack:
        folder = stack.pop()
        if fsync:
            fsync_dir(Path(folder))
        with os.scandir(folder) as it:
            for e in it:
                if e.is_dir(follow_symlinks=False):
                    stack.append(e.path)
                elif e.is_file(follow_symlinks=False):
                    rel = os.path.relpath(e.path, base).replace(os.sep, "/")
                    size = e.stat(follow_symlinks=False).st_size
                    entries.append(FileEntry(path=rel, bytes=size, sha256=sha256_file(e.path, fsync=fsync)))
    entries.sort(key=lambda f: f.path)
    return tuple(entries)


def check_unit_files(record: UnitRecord, unit_dir: Path, rehash: bool = False) -> str | None:
    """Whether a unit's files still match its record.

    Args:
        record: the unit record.
        unit_dir: the unit's folder.
        rehash: also compare sha256 (slow); otherwise only existence and size (cheap, done on every resume).

    Returns:
        None when intact, else a short reason naming the file.
    """
    for f in record.files:
        p = os.path.join(unit_dir, f.path)
        try:
            size = os.stat(p).st_size
        except FileNotFoundError:
            return f"{f.path} is missing"
        if size != f.bytes:
            return f"{f.path} has {size} bytes, the record says {f.bytes}"
        if rehash and sha256_file(p) != f.sha256:
            return f"{f.path} content changed (sha256 mismatch)"
    return None


def load_record(path: Path) -> UnitRecord:
    """Read `units/<id>.json`."""
    return UnitRecord.from_dict(read_json(path), where=str(path))


def build_manifest(
    stage: str,
    version: int,
    key: str,
    dataset: str,
    params: Any,
    inputs: dict[str, str],
    hashed_files: dict[str, str],
    records: list[UnitRecord],
) -> dict[str, Any]:
    """The manifest: deterministic (no time, host or order dependence), so resumed and fresh runs match bytewise."""
    units = sorted(records, key=lambda r: r.id)
    return {
        "schema": MANIFEST_SCHEMA,
        "stage": stage,
        "version": version,
        "key": key,
        "dataset": dataset,
        "params": params,
        "inputs": inputs,
        "hashed_files": hashed_files,
        "units": [r.to_dict() for r in units],
        "totals": {
            "units": len(units),
            "files": sum(len(r.files) for r in units),
            "bytes": sum(f.bytes for r in units for f in r.files),
        },
    }


def manifest_records(manifest: dict[str, Any], where: str) -> dict[str, UnitRecord]:
    """Unit id -> record, from a loaded manifest."""
    return {u["id"]: UnitRecord.from_dict(u, where=where) for u in manifest.get("units", [])}
