"""A folder written under a hidden name beside its final one and swapped in whole once it is complete.

`StagedFolder(final)` makes `<parent>/.<name>.partial-<pid>-<tag>` next to `final` (the same folder, so the same
file system: the swap is a rename, not a copy) and holds an exclusive `flock` on it while its process lives.
`commit(classify)` carries over into it whatever in the previous `final` belongs to the user rather than to the run
(hard links, so nothing is copied or lost), then swaps the two folders by two renames (`final` aside, the staging
folder in) and removes the previous run. Until then `final` is untouched: a run that fails leaves it as it was and
its staging folder is removed (`discard`, or when the object is collected or the interpreter exits without a commit).

A process killed outright (kill -9, SIGHUP, power loss) leaves its staging folder behind, unlocked: the next
`StagedFolder` for the same `final` removes it if it is empty, and otherwise keeps it, renamed
`.<name>.unfinished-<pid>-<tag>` (a name no run removes: a live session's frames cannot be recorded again), with a
warning. A kill between the swap's two renames is mended: a finished run (its meta.json written) is swapped in,
anything else puts the previous folder back. One whose lock is still held belongs to a live run writing into the
same `final`: that is a clear error rather than two runs interleaving their files. `final` may not be the working
folder or one above it (the swap would rename the process's own folder aside).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import errno
import logging
import os
import secrets
import shutil
import stat
import weakref
from collections.abc import Callable
from pathlib import Path, PurePosixPath

from pipeline.store import first_few, fsync_dir

try:  # POSIX only; without it there is no lock and another run's staging folder is left alone
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

logger = logging.getLogger(__name__)

__all__ = [
    "CARRY",
    "CONTAINER",
    "OUTPUT_ERRNOS",
    "RUN",
    "Kind",
    "PathKind",
    "StagedFolder",
    "check_file_target",
    "check_folder_target",
    "check_not_cwd",
    "describe",
    "is_output_error",
    "output_error",
    "path_kind",
    "restated_output_error",
    "staging_prefix",
    "what_is_at",
]

RUN = "run"
"""`classify` verdict: a file or folder the run writes: it is replaced by the new run's (or goes, if it has none)."""
CONTAINER = "container"
"""`classify` verdict: a folder the run writes into, which may also hold the user's files: looked into."""
CARRY = "carry"
"""`classify` verdict: the user's own file or folder: carried over into the new folder unchanged."""

Classify = Callable[[PurePosixPath, str], str]
"""(path relative to the folder, kind "file" | "dir" | "link") -> RUN, CONTAINER or CARRY."""


def staging_prefix(final: Path, kind: str) -> str:
    """The name prefix of `final`'s staging ("partial"), swapped-out ("replaced") or kept ("unfinished") siblings."""
    return f".{final.name}.{kind}-"


OUTPUT_ERRNOS = {
    errno.ENOSPC: ("no space is left on the device", "free space there"),
    errno.EDQUOT: ("the disk quota is used up", "free space there"),
    errno.EROFS: ("the file system is read-only", "remount it writable"),
    errno.EACCES: ("permission denied", "make it writable"),
    errno.EPERM: ("not permitted (an immutable folder? `lsattr -d` shows an i)", "undo that"),
}
"""errno -> (what it means, what to do) for the errors of writing an output that are the machine's, not the
program's: a command prints them as one line (`endo3r.options.run_cli`), not a traceback."""


def output_error(err: OSError, folder: str | Path, doing: str, other: str | None = "choose another out=") -> OSError:
    """`err`, raised while `doing` in output `folder`, as an error of the same class and errno whose message names
    the folder, the step, the file and what to do (OS messages name none of these: "[Errno 28] No space left on
    device", or a bare rename's two paths); `other` is the way round it a command has (None: none). The error is
    marked a failed write of an output (`restated_output_error`)."""
    reason, hint = OUTPUT_ERRNOS.get(err.errno, (err.strerror or str(err), None))
    where = f" ({err.filename})" if err.filename and str(err.filename) != str(folder) else ""
    todo = " or ".join(h for h in (hint, other) if h)
    return restated_output_error(
        err, folder, f"{folder}: {doing} failed: {reason}{where}" + (f"; {todo}" if todo else "")
    )


def restated_output_error(err: OSError, folder: str | Path, message: str) -> OSError:
    """`err` with `message`, its class and errno kept (a caller catching PermissionError still catches it), marked a
    failed write of output `folder` (`is_output_error`)."""
    new = type(err)(message)
    new.errno = err.errno  # run_guarded tells the machine's errors from the program's by it
    new.output_folder = str(folder)
    return new


def is_output_error(err: BaseException) -> bool:
    """Whether `err` was raised writing an output (`output_error` marked it), as opposed to the same class of error
    on a path the user named (an EACCES is PermissionError either way: its class cannot tell them apart)."""
    return getattr(err, "output_folder", None) is not None


def check_not_cwd(final: str | Path, what: str = "out=") -> None:
    """ValueError when `final` is the working folder or a folder above it.

    The swap renames `final` aside and removes it: the process would be left in a deleted folder, and every later
    relative path (its own out=) would point into nothing.
    """
    try:
        cwd = Path(os.getcwd())
    except FileNotFoundError:  # the working folder is gone already: nothing of it to protect
        return
    target = Path(os.path.realpath(final))
    if target == cwd or target in cwd.parents:
        raise ValueError(
            f"{what}{final}: is the working folder {cwd} or above it; a run is written beside {what} and renamed into "
            f"its place, which would take the working folder away: choose a folder inside it (e.g. {what}outputs/run)"
        )


class Kind(enum.Enum):
    """What a path leads to (through a link, when it is one); its words for a message are `describe`'s."""

    NOTHING = "nothing"
    FOLDER = "a folder"
    FILE = "a file"
    FIFO = "a FIFO (named pipe)"
    SOCKET = "a socket"
    CHAR_DEVICE = "a character device"
    BLOCK_DEVICE = "a block device"
    OTHER = "neither a file nor a folder"
    LOOP = "a loop"  # a link that leads back to itself


@dataclasses.dataclass(frozen=True)
class PathKind:
    """What is at a path. A link to nothing is kind NOTHING with a `link`."""

    kind: Kind
    """What the path leads to (through any links)."""
    link: str | None = None
    """The link's own text when the path is a link, else None."""

    @property
    def is_link(self) -> bool:
        return self.link is not None


_MODES = (
    (stat.S_ISDIR, Kind.FOLDER),
    (stat.S_ISREG, Kind.FILE),
    (stat.S_ISFIFO, Kind.FIFO),
    (stat.S_ISSOCK, Kind.SOCKET),
    (stat.S_ISCHR, Kind.CHAR_DEVICE),
    (stat.S_ISBLK, Kind.BLOCK_DEVICE),
)


def what_is_at(path: str | Path) -> PathKind:
    """What is at `path`, followed through a link; decisions are made on this, never on `describe`'s words (a link's
    text is the user's and could read as anything)."""
    link = os.readlink(path) if os.path.islink(path) else None
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return PathKind(Kind.NOTHING, link)
    except OSError as err:
        if err.errno == errno.ELOOP:
            return PathKind(Kind.LOOP, link)
        raise
    return PathKind(next((kind for test, kind in _MODES if test(mode)), Kind.OTHER), link)


def describe(found: PathKind) -> str:
    """`found` in words for a message: "nothing", "a folder", "a FIFO (named pipe)", ...; a link is named with what
    it points at ("a link to a folder (../x)", "a link to ../x, which does not exist")."""
    if found.link is None:
        return found.kind.value
    if found.kind is Kind.NOTHING:
        return f"a link to {found.link}, which does not exist"
    if found.kind is Kind.LOOP:
        return f"a link to {found.link}, which leads back to itself (a loop)"
    return f"a link to {found.kind.value} ({found.link})"


def path_kind(path: str | Path) -> str:
    """What is at `path`, in words for a message (`describe` of `what_is_at`)."""
    return describe(what_is_at(path))


def check_folder_target(path: str | Path, what: str, link_ok: bool = True) -> None:
    """ValueError unless `path` is a folder or nothing, before a command writes `what` into it; the OS would say only
    "[Errno 20] Not a directory" (or "File exists"), naming neither the path in the way nor what belongs there.

    Args:
        path: the folder a command writes into (made when missing).
        what: what it writes there, for the message ("the COLMAP model (colmap/sparse/0)").
        link_ok: whether a link to a folder will do (written through); False where the folder is replaced whole by
            a rename, which would replace the link rather than write where it points.
    """
    found = what_is_at(path)
    if found.kind is Kind.FOLDER and (link_ok or not found.is_link):
        return
    if found == PathKind(Kind.NOTHING):  # a link to nothing is not: the folder would be made where it points
        return
    expected = "a folder or nothing" if link_ok else "a folder (not a link) or nothing"
    raise ValueError(f"{path}: is {describe(found)}; expected {expected} there, for {what}: move it away or remove it")


def check_file_target(path: str | Path, what: str) -> None:
    """ValueError unless `path` is a regular file or nothing, before a command replaces it with `what` through a
    temporary and a rename: the rename would replace a FIFO, a device (/dev/null) or a socket by a plain file, and
    cannot replace a folder.

    A link to a file is refused too, naming where it leads: the rename replaces the link itself by a plain file and
    leaves the file it points at as it was, so the user's link is gone and the file they meant holds the old
    content. Writing through it (renaming onto the resolved target) is not done: every writer of such a file would
    have to resolve it the same way, and the target may be in a folder the temporary cannot go to; naming the
    target is the user's one-word fix. A link to nothing is still taken: it is only a name, nothing is left stale.
    """
    found = what_is_at(path)
    if found.kind is Kind.FILE and found.is_link:
        target = os.path.realpath(path)
        raise ValueError(
            f"{path}: is {describe(found)}; {what} is written beside it and renamed into its place, which would "
            f"replace the link by a plain file and leave {target} as it was: name {target} itself, or remove the link"
        )
    if found.kind in (Kind.NOTHING, Kind.FILE):  # a dangling link is only a name: the rename replaces the link
        return
    raise ValueError(
        f"{path}: is {describe(found)}; expected a regular file or nothing there, for {what} (written beside it, then "
        "renamed into its place)"
    )


def _has_frames(path: Path) -> bool:
    """Whether a staging folder holds recorded frames: a trajectory line, or any depth file."""
    with contextlib.suppress(OSError):
        if (path / "trajectory.txt").stat().st_size > 0:
            return True
    with contextlib.suppress(OSError), os.scandir(path / "depth") as entries:
        return any(True for _ in entries)
    return False


def _keep(path: Path, final: Path) -> Path:
    """Rename a staging folder to `.<name>.unfinished-<tag>` (no run removes that name); returns the new path."""
    tag = path.name.rsplit(".partial-", 1)[-1]
    kept = path.with_name(staging_prefix(final, "unfinished") + tag)
    os.rename(path, kept)
    return kept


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


def _carry(src: Path, dst: Path, rel: PurePosixPath, classify: Classify) -> list[str]:
    """Carry the CARRY entries under `src` into `dst` (made only when something goes into it); returns the entries
    carried, relative to the top folder (a carried folder is one entry)."""
    carried: list[str] = []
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
        carried.append(str(r) + ("/" if kind == "dir" else ""))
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
        check_not_cwd(final)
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
        self.in_place = False
        """Whether `commit` put the new run in place (even if a Ctrl-C / SIGTERM cut it short after that): a
        caller's interrupt handler reads it before saying that `final` is as it was."""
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
                # restated, not a fresh PermissionError: the errno and the output mark make it exit 1 (an unwritable
                # output folder), not 2 (a bad path the user named)
                raise restated_output_error(
                    err, self.final,
                    f"{self.final}: cannot create the folder a run is written into beside it ({path}): {err}; a run "
                    f"is swapped into place when finished, so {parent} must be writable",
                ) from err  # fmt: skip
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
        """Deal with the siblings other runs left: refuse a live one, finish or undo a swap cut short, keep a dead
        run's frames (as `.unfinished-`) and remove its empty staging folder."""
        parent = self.final.parent
        partial, replaced = staging_prefix(self.final, "partial"), staging_prefix(self.final, "replaced")
        others = sorted(p for p in parent.iterdir() if p.name.startswith(partial) and p != self.path and p.is_dir())
        stale: dict[str, tuple[Path, int]] = {}  # tag -> (folder, fd holding its lock)
        try:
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
                        f"{self.final}: another run (pid {pid}) is writing into it now (its unfinished folder: "
                        f"{other}); wait for it to finish or choose another out="
                    )
                stale[other.name[len(partial) :]] = (other, fd)
            self._mend_swap(parent, replaced, stale)
            for other, _ in stale.values():
                if not os.path.lexists(other):  # swapped in by `_mend_swap`
                    continue
                if _has_frames(other):
                    kept = _keep(other, self.final)
                    logger.warning(
                        "%s: a run that stopped (killed? hung up?) left its frames in %s (kept: they may be the only "
                        "copy of a live session); delete that folder if you do not need them", self.final, kept,
                    )  # fmt: skip
                else:
                    shutil.rmtree(other, ignore_errors=True)
                    logger.info("%s: removed %s, left empty by a run that stopped", self.final, other.name)
        finally:
            for _, fd in stale.values():
                os.close(fd)

    def _mend_swap(self, parent: Path, replaced: str, stale: dict[str, tuple[Path, int]]) -> None:
        """Previous runs a swap set aside: if `final` is gone (a kill between the two renames), swap in the new run
        when its staging folder was finished (meta.json), else put the previous one back; otherwise remove them."""
        swapped_out = sorted(
            (p for p in parent.iterdir() if p.name.startswith(replaced) and p.is_dir()),
            key=lambda p: p.stat().st_mtime,
            reverse=True,
        )
        for old in swapped_out:
            if os.path.lexists(self.final):
                shutil.rmtree(old, ignore_errors=True)
                continue
            new = stale.get(old.name[len(replaced) :], (None, None))[0]
            if new is not None and (new / "meta.json").is_file():
                os.rename(new, self.final)
                shutil.rmtree(old, ignore_errors=True)
                logger.warning("%s: finished the swap a kill cut short: the new run (%s) is in place, the previous "
                               "one removed", self.final, new.name)  # fmt: skip
            else:
                os.rename(old, self.final)
                logger.warning("%s: put back the previous run (%s), left aside by a swap that was cut short",
                               self.final, old.name)  # fmt: skip

    def commit(self, classify: Classify) -> int:
        """Make the staging folder `final`: carry the user's entries of the previous `final` over, swap, remove the
        previous run. On an error before the swap `final` is as it was and the staging folder is left to the caller
        (`discard`, or `keep_unfinished`). Once the new run is in place (`in_place`) nothing undoes it: a failure to
        remove the previous run is a warning, and a Ctrl-C / SIGTERM then (or one that cut the swap's bookkeeping
        short) is raised again only after that bookkeeping, so the command still stops, with the new run in place.
        Returns the number of entries carried."""
        if not self._finalizer.alive:
            raise ValueError(f"{self.final}: this staging folder was already committed or discarded")
        try:
            carried, old = self._swap(classify)
        except BaseException:
            if not self.in_place and os.path.lexists(self.path):  # not swapped in: `final` is as it was
                raise
            self._release_placed()
            raise
        self._release_placed()
        if old is not None:
            try:
                fsync_dir(self.final.parent)
                shutil.rmtree(old)
            except BaseException as err:  # even a Ctrl-C: the finished run must not be reported lost
                logger.warning(
                    "%s: the new run is in place, but removing the previous one (%s) failed (%r); the next run into "
                    "it removes the rest, or delete it", self.final, old, err,
                )  # fmt: skip
                if isinstance(err, KeyboardInterrupt):  # the user's stop (SIGTERM too) still ends the command
                    raise
        return carried

    def _placed(self) -> None:
        """Record that the new run is in place, before anything interruptible: from here on nothing may undo it or
        say that `final` is as it was (`discard` and `keep_unfinished` become no-ops)."""
        self.in_place = True
        self._finalizer.detach()

    def _release_placed(self) -> None:
        """The bookkeeping of a run in place: recorded (if a signal came before `_swap` could), its lock released."""
        if self._finalizer.alive:
            self._placed()
        if self._fd:
            os.close(self._fd.pop())

    def _swap(self, classify: Classify) -> tuple[int, Path | None]:
        """Carry and rename; returns the entries carried and the previous run's folder, set aside (or None)."""
        fsync_dir(self.path)
        if not os.path.lexists(self.final):
            os.rename(self.path, self.final)
            self._placed()
            fsync_dir(self.final.parent)
            return 0, None
        names = _carry(self.final, self.path, PurePosixPath(), classify)
        carried = len(names)
        if names:
            logger.info("%s: kept %s (not written by the run) in the new run's folder", self.final, first_few(names))
        os.chmod(self.path, stat.S_IMODE(os.stat(self.final).st_mode))
        # Two renames, not Linux's renameat2(RENAME_EXCHANGE): portable, and `_recover` mends a kill between them.
        old = self.final.parent / (staging_prefix(self.final, "replaced") + self.path.name.rsplit(".partial-")[-1])
        try:
            os.rename(self.final, old)
        except OSError as err:
            # the bare "[Errno 1] Operation not permitted: out -> .out.replaced-..." names neither the step nor a cause
            raise output_error(
                err, self.final, f"renaming it aside (to {old.name}) to put the new run in its place"
            ) from err
        try:
            os.rename(self.path, self.final)
            self._placed()
        except BaseException as err:
            if not os.path.lexists(self.path):  # a signal right after the rename: the new run is in place, kept
                self._placed()
                raise
            os.rename(old, self.final)
            if isinstance(err, OSError):
                raise output_error(err, self.final, f"renaming the new run ({self.path.name}) into its place") from err
            raise
        return carried, old

    def keep_unfinished(self, finished: bool = False) -> Path | None:
        """Give the run up but keep its files: rename the staging folder `.<name>.unfinished-<tag>` (a name no run
        removes), release its lock and log where it is. For frames that cannot be had again (a live session) whose
        finishing failed, or a `finished` run whose `commit` failed. Returns the kept folder (None after `commit` /
        `discard`, or if the rename failed: then the staging folder stays as it is, to be kept by the next run's
        recovery)."""
        if not self._finalizer.alive:
            return None
        self._finalizer.detach()
        try:
            kept = _keep(self.path, self.final)
        except OSError as err:
            logger.warning("%s: could not rename the unfinished run's folder %s (%s); it is left as it is",
                           self.final, self.path, err)  # fmt: skip
            kept = None
        finally:
            if self._fd:
                os.close(self._fd.pop())
        if kept is not None and finished:
            logger.warning("%s: the finished run could not be swapped in; it is kept in %s (%s is as it was)",
                           self.final, kept, self.final)  # fmt: skip
        elif kept is not None:
            logger.warning("%s: the run could not be finished; its files are kept in %s (%s is as it was)",
                           self.final, kept, self.final)  # fmt: skip
        return kept

    def discard(self) -> None:
        """Remove the staging folder and release its lock (`final` is left as it was); a no-op after `commit`."""
        self._finalizer()
