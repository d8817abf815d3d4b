"""The project's one progress-bar constructor: a tqdm bar on a terminal, plain lines in a log.

Every loop with a bar (the engine's units, a stage's frames, evaluation, reconstruction, export) builds it with
`progress_bar`. On a terminal that is tqdm's bar. Into anything else (a SLURM log, a pipe, a file, a capture) a
tqdm bar would write a `\\r` redraw per refresh (ten a second) and nested bars would add cursor moves or blank
lines; the log gets `LogBar`'s lines instead: no `\\r`, no escapes, a line at most every `LOG_EVERY_S` seconds and
always a final one.

Why both: someone tailing a job's log wants to see that a long loop is alive and when it will end (the periodic
line carries the count, elapsed time, rate and ETA) without a screenful per minute, and wants the log to keep how
far each loop got (the final line, written even when the loop stops on an error, reads `k/n`). A loop shorter than
the interval leaves its final line only.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any

from tqdm import tqdm

LOG_EVERY_S = 30.0
"""Seconds between a log bar's intermediate lines (its final line comes whatever the interval)."""

_LINE = "{desc}: {percentage:.0f}% {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"
_LINE_NO_TOTAL = "{desc}: {n_fmt} [{elapsed}, {rate_fmt}{postfix}]"

_now = time.monotonic  # a name tests can replace with a fake clock


def stream_is_tty(stream: Any) -> bool:
    """Whether `stream` is a terminal; False for a file, a pipe, a capture, an object without `isatty`, or closed."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def stderr_is_tty() -> bool:
    """Whether stderr (where progress bars go) is a terminal; False for a log file (SLURM), a pipe or a capture."""
    return stream_is_tty(sys.stderr)


class LogBar:
    """tqdm's interface as the project uses it (iterate, `update`, `close`, `with`; `n`, `total`) writing plain
    lines: at most one every `every_s` seconds while it runs (0: one per update), and a final one at `close` unless
    the last line already showed that count."""

    def __init__(
        self,
        iterable: Iterable | None = None,
        *,
        total: float | None = None,
        desc: str = "",
        unit: str = "it",
        disable: bool = False,
        initial: float = 0,
        file: IO[str] | None = None,
        every_s: float = LOG_EVERY_S,
    ):
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # as tqdm does: a list or range has a known end
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.n, self.initial, self.disable, self.every_s = initial, initial, disable, every_s
        self.file = sys.stderr if file is None else file
        self._start = self._last = _now()
        self._shown: float | None = None  # the count of the last line written
        self._closed = False

    def __iter__(self) -> Iterator:
        if self.iterable is None:
            raise TypeError(f"progress bar {self.desc!r} was made without an iterable; call update() instead")
        try:
            for item in self.iterable:
                yield item
                self.update()
        finally:
            self.close()  # a loop ended by an exception keeps its `k/n` line

    def __enter__(self) -> LogBar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, k: float = 1) -> None:
        self.n += k
        if not self.disable and _now() - self._last >= self.every_s:
            self._write()

    def close(self) -> None:
        if not self._closed and not self.disable and self._shown != self.n:
            self._write()
        self._closed = True

    def line(self) -> str:
        """The bar's state as one line: `desc: 40% 2/5 [00:03<00:04, 0.67frame/s]` (no percentage or ETA without
        a total)."""
        return tqdm.format_meter(
            self.n,
            self.total,
            _now() - self._start,
            prefix=self.desc,
            unit=self.unit,
            initial=self.initial,
            bar_format=_LINE if self.total else _LINE_NO_TOTAL,
        )

    def _write(self) -> None:
        self.file.write(self.line() + "\n")
        self.file.flush()
        self._last, self._shown = _now(), self.n


Bar = tqdm | LogBar
"""What `progress_bar` returns."""


def progress_bar(
    iterable: Iterable | None = None,
    *,
    total: float | None = None,
    desc: str = "",
    unit: str = "it",
    disable: bool = False,
    leave: bool = True,
    initial: float = 0,
    file: IO[str] | None = None,
    every_s: float = LOG_EVERY_S,
) -> Bar:
    """A progress bar over `iterable` (or a manual one: `update`), by where it writes: a terminal gets a tqdm bar,
    anything else a `LogBar` (see the module docstring). The arguments are tqdm's, so a call site reads as one.

    Args:
        iterable: what to iterate, or None for a manual bar.
        total: expected steps (taken from `len(iterable)` when it has one).
        desc: the label, e.g. `rectify sequence_0000`.
        unit: what one step is.
        disable: draw nothing (the iteration still runs).
        leave: keep the finished bar on a terminal (False: clear it, for a bar nested below another); a log keeps
            its final line either way, the record of how far the loop got.
        initial: steps already done before this run (a resumed stage).
        file: where to write; default: stderr at the time of the call.
        every_s: seconds between a log bar's intermediate lines (0: a line per update, for coarse steps such as
            the engine's units).
    """
    stream = sys.stderr if file is None else file
    if stream_is_tty(stream):
        return tqdm(iterable, total=total, desc=desc, unit=unit, disable=disable, leave=leave, initial=initial,
                    file=stream)  # fmt: skip
    return LogBar(
        iterable, total=total, desc=desc, unit=unit, disable=disable, initial=initial, file=stream, every_s=every_s
    )
