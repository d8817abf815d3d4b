"""How every benchmark reports: one JSON line on stdout, the same record (indented) under bench/results/.

Each record gets an `environment` entry (code revision, interpreter, torch, cores, load, GPU), because a number
only means something next to what produced it: CPU times are comparable only on a quiet machine of the same kind,
and a result from a dirty tree is not the commit's result.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
"""Where results land unless a benchmark is told otherwise."""


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=RESULTS.parent, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def environment(device: str = "cpu") -> dict:
    """What produced a measurement: commit (with `+dirty` for uncommitted changes), Python, torch, cores, GPU."""
    commit = _git("rev-parse", "--short", "HEAD")
    if commit is not None and _git("status", "--porcelain", "--untracked-files=no"):
        commit += "+dirty"
    env = {
        "commit": commit,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "loadavg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }
    try:
        import torch
    except ImportError:
        return env
    env["torch"] = torch.__version__
    env["torch_threads"] = torch.get_num_threads()
    if str(device).startswith("cuda") and torch.cuda.is_available():
        env["gpu"] = torch.cuda.get_device_name()
    return env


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
