"""A folder written under a hidden name beside its final one and swapped in whole once it is complete.

`StagedFolder(final)` makes `<parent>/.<name>.partial-<pid>-<tag>` next to `final` (the same folder, so the same
file system: the swap is a rename, not a copy) and holds an exclusive `flock` on it while its process lives.
`commit(classify)` carries over into it whatever in the previous `final` belongs to the user rather than to the run
(hard links, so nothing is copied or lost), then swaps the two folders by two renames (`final` aside, the staging
folder in) and removes the previous run. Until then `final` is untouched: a run that fails leaves it as it was and
its staging folder is removed (`discard`, or when the object is collected or the interpreter exits without a commit).

A process killed outright (kill -9, power loss) leaves its staging folder behind, unlocked: the next `StagedFolder`
for the same `final` removes it (and, if the kill came between the swap's two renames, puts the previous folder
back). One whose lock is still held belongs to a live run writing into the same `final`: that is a clear error
rather than two runs interleaving their files.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import shutil
import stat
import weakref
from collections.abc import Callable
from pathlib import Path, PurePosixPath

try:  # POSIX only; without it there is no lock and another run's staging folder is left alone
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

logger = logging.getLogger(__name__)

__all__ = ["CARRY", "CONTAINER", "RUN", "StagedFolder", "staging_prefix"]

RUN = "run"
"""`classify` verdict: a file or folder the run writes: it is replaced by the new run's (or goes, if it has none)."""
CONTAINER = "container"
"""`classify` verdict: a folder the run writes into, which may also hold the user's files: looked into."""
CARRY = "carry"
"""`classify` verdict: the user's own file or folder: carried over into the new folder unchanged."""

Classify = Callable[[PurePosixPath, str], str]
"""(path relative to the folder, kind "file" | "dir" | "link") -> RUN, CONTAINER or CARRY."""


def staging_prefix(final: Path, kind: str) -> str:
    """The name prefix of `final`'s staging ("partial") or swapped-out ("replaced") sibling folders."""
    return f".{final.name}.{kind}-"


@contextlib.contextmanager
def _no_errors(what: str):
    """Best-effort cleanup: a failure is logged, not raised over the error being handled."""
    try:
        yield
    except OSError as err:
        logger.warning("%s: %s", what, err)


def _try_lock(path: Path) -> int | None:
    """An fd holding an exclusive lock on folder `path`, or None if another process (or fd) holds it."""
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    except BaseException:
        os.close(fd)
        raise
    return fd


def _fsync_dir(path: Path) -> None:
    with _no_errors(f"{path}: fsync"):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _discard(path: Path, fd_box: list[int], made: list[Path], final: Path) -> None:
    """Remove an uncommitted staging folder (and the parents made for it, if empty); release its lock."""
    shutil.rmtree(path, ignore_errors=True)
    for parent in made:  # deepest first
        with contextlib.suppress(OSError):
            parent.rmdir()
    if fd_box:
        os.close(fd_box.pop())
    with contextlib.suppress(Exception):  # at interpreter exit logging may already be gone
        logger.info("%s: the unfinished run's folder %s was removed; %s is as it was", final, path.name, final)


def _link_or_copy(src: str, dst: Path) -> None:
    try:
        os.link(src, dst, follow_symlinks=False)
    except OSError:  # a file system without hard links, or a file on another one below a mount point
        shutil.copy2(src, dst, follow_symlinks=False)


def _carry(src: Path, dst: Path, rel: PurePosixPath, classify: Classify) -> int:
    """Carry the CARRY entries under `src` into `dst` (made only when something goes into it); returns how many
    entries were carried (a carried folder counts once)."""
    carried = 0
    for entry in sorted(os.scandir(src), key=lambda e: e.name):
        kind = "link" if entry.is_symlink() else "dir" if entry.is_dir() else "file"
        r = rel / entry.name
        verdict = classify(r, kind)
        target = dst / entry.name
        if verdict == RUN:
            continue
        if verdict == CONTAINER and kind == "dir":
            carried += _carry(Path(entry.path), target, r, classify)
            continue
        if os.path.lexists(target):  # the new run wrote that name: dropping the user's entry would lose it
            raise OSError(f"{entry.path}: cannot carry it over into the new run's folder, which has {target} too")
        dst.mkdir(parents=True, exist_ok=True)
        if kind == "dir":
            shutil.copytree(entry.path, target, symlinks=True, copy_function=_link_or_copy)
        elif kind == "link":
            os.symlink(os.readlink(entry.path), target)
        else:
            _link_or_copy(entry.path, target)
        carried += 1
    return carried


class StagedFolder:
    """A staging folder for `final`: write into `path`, then `commit` (or `discard`).

    Args:
        final: the folder the result is to have in the end (it may exist: a previous run's, to be replaced).

    Raises:
        ValueError: `final` is a file, is a mount point (a rename cannot cross into it), or another live run is
            writing into it.
        PermissionError: the folder above `final` is not writable (the staging folder goes there).
    """

    def __init__(self, final: str | Path):
        self.final = Path(os.path.realpath(final))  # a symlinked out= keeps its link: the swap is at the target
        given = Path(final)
        if self.final.exists() and not self.final.is_dir():
            raise ValueError(f"{given}: is a file, expected a folder (new or a previous run's)")
        parent = self.final.parent
        made: list[Path] = []
        p = parent
        while not p.exists():
            made.append(p)
            p = p.parent
        parent.mkdir(parents=True, exist_ok=True)
        if self.final.is_dir() and os.stat(self.final).st_dev != os.stat(parent).st_dev:
            raise ValueError(
                f"{given}: is a mount point (another file system than {parent}); a run is written beside its out= "
                f"folder and renamed into place, so choose a folder inside it"
            )
        self._fd: list[int] = []
        self.path = self._make(parent)
        self._finalizer = weakref.finalize(self, _discard, self.path, self._fd, made, self.final)
        try:
            self._recover()
        except BaseException:
            self.discard()
            raise

    def _make(self, parent: Path) -> Path:
        prefix = staging_prefix(self.final, "partial") + f"{os.getpid()}-"
        for _ in range(20):
            path = parent / (prefix + secrets.token_hex(4))
            try:
                path.mkdir()  # mode from the umask, as a plain mkdir of out= would have it
            except FileExistsError:
                continue
            except PermissionError as err:
                raise PermissionError(
                    f"{self.final}: cannot create the folder a run is written into beside it ({path}): {err}; a run "
                    f"is swapped into place when finished, so {parent} must be writable"
                ) from err
            if fcntl is None:
                return path
            try:
                fd = _try_lock(path)
            except FileNotFoundError:  # another run's stale-folder cleanup took it before the lock: try again
                continue
            if fd is not None and os.path.exists(path) and os.fstat(fd).st_ino == os.stat(path).st_ino:
                self._fd.append(fd)
                return path
            if fd is not None:
                os.close(fd)
        raise OSError(f"{self.final}: could not create a staging folder in {parent}")

    def _recover(self) -> None:
        """Deal with the siblings other runs left: refuse a live one, remove a dead one's, restore a swapped-out one."""
        parent = self.final.parent
        partial, replaced = staging_prefix(self.final, "partial"), staging_prefix(self.final, "replaced")
        others = sorted(p for p in parent.iterdir() if p.name.startswith(partial) and p != self.path and p.is_dir())
        stale = []
        for other in others:
            if fcntl is None:
                logger.warning("%s: another run's unfinished folder (no locks here to tell if it is live)", other)
                continue
            try:
                fd = _try_lock(other)
            except FileNotFoundError:  # finished or cleaned up meanwhile
                continue
            if fd is None:
                pid = other.name[len(partial) :].split("-")[0]
                raise ValueError(
                    f"{self.final}: another run (pid {pid}) is writing into it now (its unfinished folder: {other}); "
                    f"wait for it to finish or choose another out="
                )
            stale.append((other, fd))
        for other, fd in stale:
            shutil.rmtree(other, ignore_errors=True)
            os.close(fd)
            logger.warning("%s: removed %s, left unfinished by a run that stopped (killed?)", self.final, other.name)
        swapped_out = sorted(
            (p for p in parent.iterdir() if p.name.startswith(replaced) and p.is_dir()),
            key=lambda p: p.stat().st_mtime,
            reverse=True,
        )
        for old in swapped_out:
            if not os.path.lexists(self.final):  # killed between the swap's two renames
                os.rename(old, self.final)
                logger.warning("%s: put back the previous run (%s), left aside by a swap that was cut short",
                               self.final, old.name)  # fmt: skip
            else:
                shutil.rmtree(old, ignore_errors=True)

    def commit(self, classify: Classify) -> int:
        """Make the staging folder `final`: carry the user's entries of the previous `final` over, swap, remove the
        previous run. On an error `final` is as it was (and the staging folder is removed). Returns the number of
        entries carried over."""
        if not self._finalizer.alive:
            raise ValueError(f"{self.final}: this staging folder was already committed or discarded")
        try:
            carried = self._swap(classify)
        except BaseException:
            self.discard()
            raise
        self._finalizer.detach()
        if self._fd:
            os.close(self._fd.pop())
        return carried

    def _swap(self, classify: Classify) -> int:
        _fsync_dir(self.path)
        if not os.path.lexists(self.final):
            os.rename(self.path, self.final)
            _fsync_dir(self.final.parent)
            return 0
        carried = _carry(self.final, self.path, PurePosixPath(), classify)
        if carried:
            logger.info("%s: carried over %d file(s)/folder(s) of yours the run does not write", self.final, carried)
        os.chmod(self.path, stat.S_IMODE(os.stat(self.final).st_mode))
        # Two renames, not Linux's renameat2(RENAME_EXCHANGE): portable, and `_recover` mends a kill between them.
        old = self.final.parent / (staging_prefix(self.final, "replaced") + self.path.name.rsplit(".partial-")[-1])
        os.rename(self.final, old)
        try:
            os.rename(self.path, self.final)
        except BaseException:
            os.rename(old, self.final)
            raise
        _fsync_dir(self.final.parent)
        with _no_errors(f"{old}: removing the previous run"):
            shutil.rmtree(old)
        return carried

    def discard(self) -> None:
        """Remove the staging folder and release its lock (`final` is left as it was); a no-op after `commit`."""
        self._finalizer()
