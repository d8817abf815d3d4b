"""How every benchmark reports: one JSON line on stdout, the same record (indented) under bench/results/.

Each record gets an `environment` entry (`endo3r.provenance`: code revision, interpreter, torch, cores, load, GPU),
because a number only means something next to what produced it: CPU times are comparable only on a quiet machine
of the same kind, and a result from a dirty tree is not the commit's result.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
"""Where results land unless a benchmark is told otherwise."""

sys.path.insert(0, str(RESULTS.parents[1]))
from endo3r.provenance import provenance  # noqa: E402


def repo_relative(path: str | Path) -> str:
    """`path` as a record names it: relative to the repository when it lies inside it (an absolute path names one
    clone, and the record is read in others), else absolute."""
    p = Path(path).expanduser().resolve()
    root = RESULTS.parents[1]
    return str(p.relative_to(root)) if p.is_relative_to(root) else str(p)


def environment(device: str = "cpu") -> dict:
    """What produced a measurement (`endo3r.provenance.provenance`)."""
    return provenance(device)


def write_result(record: dict, out: str | Path, device: str = "cpu", compact: bool = False) -> Path:
    """Print `record` as one JSON line and write it to `out` (a name under bench/results/ or a path), atomically.

    Args:
        record: the measurement; an `environment` entry is added unless it has one.
        out: file name (``"engine.json"``) under bench/results/, or a path.
        device: the device the measurement ran on (for the GPU name).
        compact: write the file as one line (the printed line is always one line).

    Returns:
        The path written.
    """
    record.setdefault("environment", environment(device))
    path = Path(out)
    if "/" not in str(out) and os.sep not in str(out):  # a bare name; `./x.json` is a path (the current folder)
        path = RESULTS / path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=None if compact else 2) + "\n")
    os.replace(tmp, path)
    print(json.dumps(record))
    print(f"wrote {path}", file=sys.stderr)
    return path


class Stopped(Exception):
    """Raised in the main thread on SIGTERM (bench/gpu.sh's `timeout`), so a benchmark writes what it measured."""


_signalled: list[int] = []
"""Signals `install_stop_handler`'s handler received, in order."""


def stop_signal() -> int | None:
    """The first signal that stopped this process (`install_stop_handler`), or None.

    Library code may wrap our `Stopped` in an error of its own (dynamo does): this tells such an error, which must
    stop the remaining parts too, from an ordinary failure of one part.
    """
    return _signalled[0] if _signalled else None


def install_stop_handler(when: str = ""):
    """Make SIGTERM raise `Stopped` ("stopped by signal N (a time limit) <when>") in the main thread.

    Why pycolmap is imported here first: its glog installs a failure-signal handler for SIGTERM when the module is
    imported, which dumps a stack and aborts the process, so a benchmark stopped by `timeout` would write nothing.
    Imported before our handler is set, it is replaced by ours; imported after (the camera backends import it
    lazily, mid-run), it would replace ours. Lightning keeps ours: its own SIGTERM handler calls the one it finds.

    Args:
        when: what the stop came before, for the message ("before the end", "before the last step").

    Returns:
        The previous SIGTERM handler, for `signal.signal` to put back (None: one installed outside Python, which
        cannot be put back).
    """
    try:
        import pycolmap  # noqa: F401
    except ImportError:  # the opencv / gauss_newton camera backends run without it
        pass
    suffix = f" {when}" if when else ""

    def stop(signum, frame) -> None:
        _signalled.append(signum)
        raise Stopped(f"stopped by signal {signum} (a time limit){suffix}")

    return signal.signal(signal.SIGTERM, stop)
