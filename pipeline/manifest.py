"""Unit records and the stage manifest (the commit marker), and checking them against the files on disk."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pipeline.store import UNITS_DIR, fsync_dir, read_json, sha256_file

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
    digest: str | None = None
    """The unit's input digest (`keys.unit_digest`): equal digests mean equal outputs, so a later key can reuse the
    unit. None in records written before digests existed (or by callers that give none); those are never reused."""

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (`digest` only when there is one, so records without it read as they always did)."""
        out = {"id": self.id, "files": [asdict(f) for f in self.files], "info": self.info}
        if self.digest is not None:
            out["digest"] = self.digest
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> UnitRecord:
        """Parse a record; a malformed one raises ValueError naming `where`."""
        try:
            files = tuple(
                FileEntry(path=str(f["path"]), bytes=int(f["bytes"]), sha256=str(f["sha256"])) for f in d["files"]
            )
            digest = d.get("digest")
            return cls(
                id=str(d["id"]),
                files=files,
                info=dict(d.get("info", {})),
                digest=None if digest is None else str(digest),
            )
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


def record_path(partial: Path, unit: str) -> Path:
    """Where a unit's record goes inside a stage folder (partial or finished)."""
    return Path(partial) / UNITS_DIR / f"{unit}.json"


def read_record(partial_dir: Path, unit: str) -> tuple[UnitRecord | None, str | None]:
    """A unit's record in a stage folder, read but not checked against its files.

    Returns:
        (record, None) when it reads and names `unit`; (None, reason) when it is malformed or names another unit;
        (None, None) when there is none.
    """
    path = record_path(partial_dir, unit)
    try:
        rec = load_record(path)
    except FileNotFoundError:
        return None, None
    except (ValueError, OSError) as e:
        return None, str(e)
    if rec.id != unit:
        return None, f"record names unit {rec.id!r}"
    return rec, None


def check_record(partial_dir: Path, unit: str, rehash: bool) -> tuple[UnitRecord | None, str | None]:
    """A unit's record in a stage folder if it is intact: it reads, names `unit`, and its files match it.

    The one check of a partial folder's records (resume, claim, reuse of an old key's unit); it never deletes:
    dropping a bad record is the job of the caller that owns the unit.

    Args:
        partial_dir: the stage folder holding `units/<unit>.json` and `<unit>/`.
        unit: unit id.
        rehash: also compare every file's sha256 (`--verify`); otherwise existence and size only.

    Returns:
        (record, None) when intact; (None, reason) when it is bad (naming the file); (None, None) when there is no
        record.
    """
    rec, reason = read_record(partial_dir, unit)
    if rec is None:
        return None, reason
    reason = check_unit_files(rec, Path(partial_dir) / unit, rehash=rehash)
    return (rec, None) if reason is None else (None, reason)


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
