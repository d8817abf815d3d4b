"""What produced a result: code revision, software, machine, command line.

A training run, an evaluation summary and a benchmark number are only reproducible next to the code and the
software they came from, and a run folder resumed three times may have been trained by three revisions. Each of
those records `provenance()`; the training appends one entry per launch to `runs/<mix>/<exp>/provenance.jsonl`.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from endo3r.paths import source_checkout

__all__ = ["provenance", "append_provenance"]

REPO = source_checkout()
"""The source checkout this code runs from; None for an installed wheel, whose site-packages may lie inside some
other git repository (a project's .venv) whose revision is not this code's."""


def _git(*args: str) -> str | None:
    if REPO is None:
        return None
    try:
        out = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _version(module: str) -> str | None:
    mod = sys.modules.get(module)
    if mod is None:  # report only what this process uses: importing lightning here would cost seconds
        return None
    return getattr(mod, "__version__", None)


def provenance(device: str | None = None) -> dict:
    """The code revision (`+dirty` with uncommitted changes to tracked files; None outside a git checkout), the
    package version, Python, torch / torchvision / lightning (those this process imported), CUDA and the GPUs,
    cores and load, host, command line and UTC time.

    Args:
        device: the device the result was computed on; a CUDA device adds its name as `device_name`.
    """
    from endo3r import __version__

    commit = _git("rev-parse", "--short=12", "HEAD")
    if commit is not None and _git("status", "--porcelain", "--untracked-files=no"):
        commit += "+dirty"
    out = {
        "commit": commit,
        "endo3r": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(terse=True),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "loadavg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "argv": list(sys.argv),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    for name in ("torch", "torchvision", "lightning"):
        version = _version(name)
        if version is not None:
            out[name] = str(version)
    torch = sys.modules.get("torch")
    if torch is not None:
        out["torch_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            out["cuda"] = torch.version.cuda
            out["gpus"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
        if device is not None and str(device).startswith("cuda") and torch.cuda.is_available():
            out["device_name"] = torch.cuda.get_device_name(torch.device(device))
    return out


def append_provenance(path: str | Path, **extra) -> dict:
    """Add one `provenance()` entry (plus `extra`, e.g. the step a run resumed from) to a JSON-lines file,
    rewriting it under a temporary name so a crash never leaves a torn line. Returns the entry.

    Raises:
        ValueError: an `extra` key is also a `provenance()` key (one of the two values would be lost).
    """
    path = Path(path)
    base = provenance()
    clash = sorted(set(extra) & set(base))
    if clash:
        raise ValueError(f"append_provenance: extra key(s) {clash} would be overwritten by provenance(); rename them")
    entry = {**extra, **base}
    lines = path.read_text().splitlines() if path.is_file() else []
    lines.append(json.dumps(entry, sort_keys=True))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write("\n".join(lines) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return entry
