"""Method names for results: what a checkpoint path says about the run that trained it.

A `make train` checkpoint lies in its run folder, `runs/<mix>/<exp>/checkpoints/<name>.ckpt` (SLURM's requeue files
`runs/<mix>/<exp>/hpc_ckpt_<n>.ckpt`), so its name is the run's, not the file's (every run has a `last.ckpt`); any
other file (a released `endo3r.pth`, an export) is named by its stem. The report's default labels and the demo's
default output folder both come from here.
"""

from __future__ import annotations

import re
from pathlib import Path, PurePath

from endo3r.paths import RUN_CHECKPOINTS

RANDOM_LABEL = "random-init"
"""The name of random weights (no checkpoint)."""

_HPC = re.compile(r"^hpc_ckpt_\d+\.ckpt$")


def run_folder(ckpt: str | PurePath) -> PurePath | None:
    """The training run folder a checkpoint lies in (`runs/<mix>/<exp>`), or None for a file outside one."""
    path = PurePath(ckpt)
    if path.suffix != ".ckpt":
        return None
    if path.parent.name == RUN_CHECKPOINTS and path.parent.parent.name:
        return path.parent.parent
    if _HPC.match(path.name) and path.parent.name:
        return path.parent
    return None


def checkpoint_label(ckpt: str | PurePath | None, qualified: bool = False) -> str:
    """The method name of a checkpoint.

    Args:
        ckpt: its path; None = random weights.
        qualified: for a run's checkpoint, `<mix>/<exp>` instead of `<exp>` (to tell apart runs of one name in
            several mixes).

    Returns:
        `<exp>` (or `<mix>/<exp>`) for `runs/<mix>/<exp>/checkpoints/last.ckpt` and the run's hpc files; the same
        with ` (<stem>)` for its other checkpoints (`epoch=3-step=800`); the file's stem otherwise; `random-init`
        for None.
    """
    if ckpt is None or str(ckpt) == "":
        return RANDOM_LABEL
    path = PurePath(str(ckpt))
    run = run_folder(path)
    if run is None:
        return path.stem
    name = f"{run.parent.name}/{run.name}" if qualified and run.parent.name else run.name
    if path.stem == "last" or _HPC.match(path.name):
        return name
    return f"{name} ({path.stem})"


def folder_name(label: str) -> str:
    """`label` as one path component: characters other than letters, digits, `.`, `_` and `-` become `_`."""
    return re.sub(r"[^\w.-]+", "_", label).strip("_") or "run"


def is_same_file(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name one existing file (False when either does not exist)."""
    try:
        return Path(a).resolve(strict=True) == Path(b).resolve(strict=True)
    except OSError:
        return False
