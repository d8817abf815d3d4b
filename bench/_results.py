"""How every benchmark reports: one JSON line on stdout, the same record (indented) under bench/results/.

Each record gets an `environment` entry (`endo3r.provenance`: code revision, interpreter, torch, cores, load, GPU),
because a number only means something next to what produced it: CPU times are comparable only on a quiet machine
of the same kind, and a result from a dirty tree is not the commit's result.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
"""Where results land unless a benchmark is told otherwise."""

sys.path.insert(0, str(RESULTS.parents[1]))
from endo3r.provenance import provenance  # noqa: E402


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
    if path.parent == Path("."):
        path = RESULTS / path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=None if compact else 2) + "\n")
    os.replace(tmp, path)
    print(json.dumps(record))
    print(f"wrote {path}", file=sys.stderr)
    return path
