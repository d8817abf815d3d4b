"""SIGTERM (scancel, a SLURM time limit, `kill`) ends a prepare as Ctrl-C does: the CLI installs `on_sigterm`, which
raises `Terminated` in the main thread. An exception raised by a signal handler is lost when the main thread is in a
weakref callback or `__del__` at that moment (Python prints "Exception ignored in ..." and goes on), so the signal is
also remembered and `check` raises it again at the next unit or stage boundary."""

from __future__ import annotations

__all__ = ["Terminated", "check", "on_sigterm", "reset"]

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
