"""The record of `prepare` invocations in a cache root, so `gc` keeps what overrides prepared.

A plain `mix=<name>` composition does not reach the keys an invocation with `key=value` overrides wrote (other
params, another raw root, strict code keys), so `gc` would call those folders unreachable. Every `prepare` that
writes therefore appends its mix and overrides, as given, to `<cache_root>/.prepare_history.jsonl`, one JSON
object a line::

    {"mix": "synthetic", "overrides": ["stages.count.params.scale=2"], "env": {"ENDO3R_RAW": "/data/raw"},
     "cwd": "/work/main", "configs_dir": "/work/main/configs", "time": "2025-01-01T12:00:00Z"}

The overrides alone do not fix the keys: the configs interpolate environment variables (`${oc.env:ENDO3R_RAW}` in
a dataset's `source.root`) and a relative `source.root` resolves against the working directory. So a line also
records the value of every environment variable the composition read (`env`, null for an unset one; `compose`
collects them on `PrepareConfig.env_read`) and the working directory (`cwd`); `compose_invocation` composes with
those values again (without touching the process environment) and makes relative source roots absolute against
that folder, so `gc` run from another shell or folder keeps what the prepare wrote. Lines without `env` / `cwd`
(written before they were recorded, or by a caller that did not know them) are composed with the current
environment and folder.

The configs folder decides the keys as much as the overrides do (`--configs-dir my_configs`, what `endo3r prepare`
does under ENDO3R_CONFIGS, may edit any stage param), so a line records it too, absolute (`configs_dir`), and
`compose_invocation` composes with that folder rather than the caller's. A line without it (written before it was
recorded) composes with the caller's configs folder. A recorded folder that no longer exists cannot say what the
invocation planned: `compose_invocation` refuses it, naming the folder and the line (gc then deletes nothing).

A damaged line (a crash mid-write, a hand edit) makes `read_history` refuse, since gc must not guess what it
meant; `record_invocation` only warns about it (the history is gc's bookkeeping, it must not block a prepare),
ends the damaged line with a newline if it has none and still appends its own line.

Identical invocations (same mix, overrides, environment, folder and configs folder) are recorded once (the first
time). Runtime flags (--workers, --shard, ...) are not recorded: they never change a key. Deleting the file, or
some of its lines, forgets those invocations.

`status` reads the history too (`invocations_of`, `compose_invocation`): a stage that is not cached under the
composition it shows may be cached under a recorded invocation's overrides, and it says so.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pipeline.config import PrepareConfig, compose
from pipeline.store import LOCK_SUFFIX, LOCKS_DIR, folder_lock

log = logging.getLogger(__name__)

HISTORY_NAME = ".prepare_history.jsonl"


@dataclass(frozen=True)
class Invocation:
    """One recorded `prepare` invocation."""

    mix: str
    """The mix it prepared (the resolved name, also when it came from prepare.yaml's default)."""
    overrides: tuple[str, ...]
    """Its `key=value` overrides exactly as given, `mix=` ones left out."""
    time: str = ""
    """UTC time of its first recording, ISO 8601."""
    line: int = 0
    """1-based line of the history file it was read from (0: not read from a file)."""
    env: tuple[tuple[str, str | None], ...] | None = None
    """(name, value) of each environment variable its composition read, sorted (value None: unset); None for a
    line without them (written before they were recorded, or by a caller that did not pass them): it composes with
    the current environment."""
    cwd: str | None = None
    """Its absolute working directory (relative source roots resolve against it); None: not recorded (the
    current one then)."""
    configs_dir: str | None = None
    """The absolute configs folder it composed from; None: not recorded (the caller's configs folder then)."""

    def same_as(self, other: Invocation) -> bool:
        """Whether both would compose the same keys from the same configs (time and line do not count)."""
        mine = (self.mix, self.overrides, self.env, self.cwd, self.configs_dir)
        return mine == (other.mix, other.overrides, other.env, other.cwd, other.configs_dir)

    def context(self) -> str:
        """The recorded environment and folder, for messages (`env ENDO3R_RAW=/x; cwd /w`), or "" if none."""
        parts = []
        if self.env:
            parts.append("env " + " ".join(f"{k}={'(unset)' if v is None else v}" for k, v in self.env))
        if self.cwd:
            parts.append(f"cwd {self.cwd}")
        if self.configs_dir:
            parts.append(f"configs {self.configs_dir}")
        return "; ".join(parts)

    def compose_overrides(self) -> list[str]:
        """The overrides that compose it again, mix last so it wins."""
        return [*self.overrides, f"mix={self.mix}"]

    def describe(self) -> str:
        """`mix=<m> k=v ...`, as one would type it."""
        return " ".join([f"mix={self.mix}", *self.overrides])


def history_path(cache_root: Path | str) -> Path:
    """The history file of a cache root."""
    return Path(cache_root) / HISTORY_NAME


def _lock_file(cache_root: Path) -> Path:
    return cache_root / LOCKS_DIR / f"prepare_history{LOCK_SUFFIX}"


def strip_mix(overrides: list[str]) -> list[str]:
    """Overrides without their `mix=` entries (the mix is recorded on its own)."""
    return [o for o in overrides if not o.startswith("mix=")]


def read_history(cache_root: Path | str) -> list[Invocation]:
    """The recorded invocations of a cache root, in file order; none when there is no history file.

    Raises:
        ValueError: a line that is not a recorded invocation, naming the file and line (gc must not guess what a
            damaged line meant).
    """
    found, damaged = scan_history(cache_root)
    if damaged:
        raise ValueError(damaged[0])
    return found


def scan_history(cache_root: Path | str) -> tuple[list[Invocation], list[str]]:
    """The readable invocations of a cache root's history, and one message per damaged line (file, line, fix).

    For callers that may go on past damage (`record_invocation`); gc goes through `read_history`, which refuses.
    """
    path = history_path(cache_root)
    if not path.is_file():
        return [], []
    out, damaged = [], []
    for n, text in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        if not text.strip():
            continue
        try:
            out.append(_parse_line(path, n, text))
        except ValueError as e:
            damaged.append(str(e))
    return out, damaged


def _parse_line(path: Path, n: int, text: str) -> Invocation:
    """Line `n` of history file `path` as an Invocation.

    Raises:
        ValueError: it is not one, naming the file and line and how to fix it.
    """
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(
            f"{path}: line {n} is not valid JSON ({e}); fix or delete that line (deleting forgets the invocation)"
        ) from e
    ok = (
        isinstance(obj, dict)
        and isinstance(obj.get("mix"), str)
        and isinstance(obj.get("overrides"), list)
        and all(isinstance(o, str) for o in obj["overrides"])
        and _valid_env(obj.get("env"))
        and _absent_or_abs(obj.get("cwd"))
        and _absent_or_abs(obj.get("configs_dir"))
    )
    if not ok:
        raise ValueError(
            f'{path}: line {n} is {text!r}; expected {{"mix": str, "overrides": [str, ...], "env": {{name: str '
            'or null}, "cwd": absolute path, "configs_dir": absolute path, "time": str}} (env, cwd and configs_dir '
            "optional); fix or delete that line (deleting forgets the invocation)"
        )
    env = obj.get("env")
    return Invocation(
        obj["mix"],
        tuple(obj["overrides"]),
        str(obj.get("time", "")),
        n,
        env=None if env is None else tuple(sorted(env.items())),
        cwd=obj.get("cwd"),
        configs_dir=obj.get("configs_dir"),
    )


def _absent_or_abs(value: Any) -> bool:
    """Whether a line's path entry is absent (null) or an absolute path."""
    return value is None or (isinstance(value, str) and os.path.isabs(value))


def _valid_env(env: Any) -> bool:
    """Whether a line's `env` is absent or a mapping of names to strings or null."""
    if env is None:
        return True
    return isinstance(env, dict) and all(isinstance(k, str) and isinstance(v, str | None) for k, v in env.items())


def record_invocation(
    cache_root: Path | str,
    mix: str,
    overrides: list[str],
    env: Mapping[str, str | None] | None = None,
    cwd: Path | str | None = None,
    configs_dir: Path | str | None = None,
) -> bool:
    """Append an invocation to the cache root's history unless an identical one is there.

    Shards of one SLURM array record at the same moment: the check and the append run under a file lock, and
    the line goes out in one `O_APPEND` write, so even where the filesystem refuses locks (then a duplicate
    line is possible, which is harmless) lines never interleave.

    Args:
        cache_root: the cache root `prepare` writes to (created if missing).
        mix: the mix name.
        overrides: the `key=value` overrides as given; `mix=` ones are dropped.
        env: the environment variables its composition read (`PrepareConfig.env_read`: name -> value, None:
            unset); None when unknown: the line then has no `env` and composes with the environment gc finds.
        cwd: its working directory; default: the current one.
        configs_dir: the configs folder it composed from (made absolute against `cwd`); None: not recorded (gc
            then composes the line with its own configs folder).

    Returns:
        True if a line was appended, False if the invocation was already recorded.

    Raises:
        PermissionError: the cache root, its lock folder or the history file is not writable here.

    A damaged existing line is logged as a warning (file, line, that gc refuses until it is fixed) and the line is
    appended anyway: the history is gc's bookkeeping and must not stop a prepare.
    """
    cache_root = Path(cache_root)
    new = Invocation(
        mix,
        tuple(strip_mix(list(overrides))),
        env=None if env is None else tuple(sorted(dict(env).items())),
        cwd=os.path.abspath(os.getcwd() if cwd is None else cwd),
    )
    if configs_dir is not None:
        new = dataclasses.replace(new, configs_dir=os.path.normpath(os.path.join(new.cwd, os.fspath(configs_dir))))
    cache_root.mkdir(parents=True, exist_ok=True)
    path = history_path(cache_root)
    with folder_lock(_lock_file(cache_root)):
        found, damaged = scan_history(cache_root)
        for problem in damaged:
            log.warning("warning: %s; this prepare goes on, but gc refuses to delete anything until then", problem)
        if any(new.same_as(old) for old in found):
            return False
        stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        record: dict[str, Any] = {"mix": new.mix, "overrides": list(new.overrides)}
        if new.env is not None:
            record["env"] = dict(new.env)
        record["cwd"] = new.cwd
        if new.configs_dir is not None:
            record["configs_dir"] = new.configs_dir
        record["time"] = stamp
        line = json.dumps(record, ensure_ascii=True)
        # a damaged last line without its newline would swallow this one: end it first, so it stays one line
        lead = b"" if _ends_with_newline(path) else b"\n"
        data = lead + (line + "\n").encode("utf-8")
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            written = os.write(fd, data)
            if written != len(data):  # a short write would leave half a line; say so rather than hide it
                raise OSError(f"{path}: wrote {written} of {len(data)} bytes of a history line")
            os.fsync(fd)
        finally:
            os.close(fd)
    return True


def _ends_with_newline(path: Path) -> bool:
    """Whether a file is missing, empty or ends with a newline (so an appended line starts a line of its own)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() == 0:
                return True
            f.seek(-1, os.SEEK_END)
            return f.read(1) == b"\n"
    except FileNotFoundError:
        return True


def invocations_of(cache_root: Path | str, mix: str) -> list[Invocation]:
    """The recorded invocations of one mix, most recently recorded first.

    An invocation is recorded at its first run only, so "most recent" is the order of first runs: rerunning an
    older invocation does not move it to the front.

    Raises:
        ValueError: the history file is damaged (see `read_history`).
    """
    return [inv for inv in reversed(read_history(cache_root)) if inv.mix == mix]


def last_invocation(cache_root: Path | str, mix: str) -> Invocation:
    """The invocation of `mix` recorded last in the cache root's history.

    Raises:
        ValueError: the history is damaged, or holds no invocation of `mix` (naming the file and the mixes it has).
    """
    found = invocations_of(cache_root, mix)
    if not found:
        path = history_path(cache_root)
        mixes = sorted({inv.mix for inv in read_history(cache_root)})
        where = f"{path} records mixes {mixes}" if mixes else f"{path} does not exist or is empty"
        raise ValueError(f"no recorded prepare of mix {mix!r}: {where}; run `prepare mix={mix}` first")
    return found[0]


def compose_invocation(
    inv: Invocation, configs_dir: Path | str, cache_root: Path | str, registry: Any = None
) -> tuple[PrepareConfig, bool]:
    """Compose a recorded invocation with today's configs, at the cache root whose history recorded it.

    It composes from its recorded configs folder when the line has one, else from `configs_dir`.

    Its recorded environment is what `${oc.env:...}` reads (so `${oc.env:ENDO3R_RAW}` gives what it gave then), and a
    relative `root` of a dataset's source mapping is made absolute against its recorded working directory. A line
    without them composes with the current environment and folder.

    Args:
        inv: the recorded invocation.
        configs_dir: the configs folder for a line that recorded none.
        cache_root: the cache root holding its history line: its outputs are there, whatever `cache_root=` it was
            given (a relative one resolves against another working directory).
        registry: passed on to `compose` (default: the `registry` config key).

    Returns:
        (the composed config, whether its own `cache_root` differed from `cache_root` and was replaced).

    Raises:
        ValueError: it no longer composes, or its recorded configs folder is gone, naming the history line and how
            to forget it.
    """
    path = history_path(cache_root)
    if inv.configs_dir is not None:
        if not os.path.isdir(inv.configs_dir):
            raise ValueError(
                f"{path}: line {inv.line} ({inv.describe()}) was prepared with configs folder {inv.configs_dir}, "
                "which no longer exists, so what it prepared cannot be known; restore that folder, or delete that "
                f"line of {path} to forget the invocation"
            )
        configs_dir = inv.configs_dir
    try:
        env = dict(inv.env) if inv.env is not None else None
        cfg = compose(configs_dir, inv.compose_overrides(), registry=registry, env=env)
    except ValueError as e:
        raise ValueError(
            f"{path}: line {inv.line} ({inv.describe()}) no longer composes with today's configs: {e}. "
            f"Fix the configs, or delete that line of {path} to forget the invocation"
        ) from e
    if inv.cwd is not None:
        cfg = _roots_against(cfg, inv.cwd)
    root = Path(cache_root).expanduser().resolve()
    moved = Path(cfg.cache_root).resolve() != root
    return (dataclasses.replace(cfg, cache_root=root) if moved else cfg), moved


def _roots_against(cfg: PrepareConfig, cwd: str) -> PrepareConfig:
    """`cfg` with each dataset's relative `source.root` joined to `cwd` (the folder it was relative to).

    The source mapping is opaque to the engine; `root` is the one entry every registry's sources take for their
    folder, so it is the one the working directory decides. Other relative paths (a weights file) are left as
    they are: where they name nothing here the dataset's keys cannot be computed, and gc keeps its folders.
    """
    datasets = {}
    for name, ds in cfg.datasets.items():
        root = ds.source.get("root") if isinstance(ds.source, Mapping) else None
        if isinstance(root, str) and root and not os.path.isabs(root):
            ds = dataclasses.replace(ds, source={**ds.source, "root": os.path.normpath(os.path.join(cwd, root))})
        datasets[name] = ds
    return dataclasses.replace(cfg, datasets=datasets)
