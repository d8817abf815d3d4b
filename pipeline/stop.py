"""SIGTERM (scancel, a SLURM time limit, `kill`) ends a prepare as Ctrl-C does: the CLI installs `on_sigterm`, which
raises `Terminated` in the main thread. An exception raised by a signal handler is lost when the main thread is in a
weakref callback or `__del__` at that moment (Python prints "Exception ignored in ..." and goes on), so the signal is
also remembered and `check` raises it again at the next unit or stage boundary."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["Terminated", "check", "on_sigterm", "reset", "sigterm_as_ctrl_c"]

_received: list[int] = []


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so it ends as Ctrl-C does: the pool stopped, the line that resumes printed
    (exit status 143, the shell's for SIGTERM)."""


def on_sigterm(signum, frame) -> None:
    """The SIGTERM handler: remember the signal, raise `Terminated`."""
    _received.append(signum)
    raise Terminated()


def check() -> None:
    """Raise `Terminated` if a SIGTERM arrived whose exception was lost (see the module docstring)."""
    if _received:
        raise Terminated()


def reset() -> None:
    """Forget a received SIGTERM (a host that runs several prepares in one process, tests)."""
    _received.clear()


@contextlib.contextmanager
def sigterm_as_ctrl_c(import_pycolmap: bool = True) -> Iterator[None]:
    """SIGTERM (kill, a scheduler's stop) ends a command as Ctrl-C does while inside: `on_sigterm`, in the main
    thread, so its cleanup (a staging folder removed or kept) runs and it exits 143. Shared by the commands that run
    the model (`endo3r.reconstruct`, `endo3r.evaluation.evaluate`) and `pipeline prepare`.

    pycolmap is imported first: on import it installs its own handler, which dumps a C++ stack and kills the
    process, leaving the staging folder behind; imported later (the camera fit imports it lazily) it would replace
    this one. `import_pycolmap=False` skips that (~0.15 s) for a command that never imports it."""
    if import_pycolmap:
        with contextlib.suppress(ImportError):
            import pycolmap  # noqa: F401

    if threading.current_thread() is not threading.main_thread():  # handlers live in the main thread only
        yield
        return
    reset()
    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
