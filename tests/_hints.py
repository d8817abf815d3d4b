"""Test helpers for the printed commands (`endo3r.cli.uses_make`): a clone folder run from its own `.venv` or not,
and the (mix, arguments) of a printed prepare command in whichever form it was written."""

from __future__ import annotations

import shlex
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def clone_folder(parent: Path, own_venv: bool) -> Path:
    """A folder holding the repository's Makefile, like a clone; with `own_venv` its `.venv` is this interpreter's
    environment (as when the tests run from the clone's own `.venv`), else it has none (make would create one)."""
    folder = parent / ("clone_venv" if own_venv else "clone")
    folder.mkdir()
    shutil.copy(REPO / "Makefile", folder / "Makefile")
    if own_venv:
        (folder / ".venv").symlink_to(sys.prefix)
    return folder


def prepare_words(command: str) -> tuple[str, list[str]]:
    """(mix, the prepare arguments) of a printed prepare command: `make prepare-data MIX=<m> ARGS='...'`, `endo3r
    prepare mix=<m> ...` or `<python> -m endo3r.cli prepare mix=<m> ...`."""
    words = shlex.split(command)
    if words[:2] == ["make", "prepare-data"]:
        assert words[2].startswith("MIX=") and len(words) <= 4, command
        args = shlex.split(words[3].removeprefix("ARGS=")) if len(words) > 3 else []
        return words[2].removeprefix("MIX="), args
    head = ["endo3r", "prepare"] if words[0] == "endo3r" else [words[0], "-m", "endo3r.cli", "prepare"]
    assert words[: len(head)] == head and words[len(head)].startswith("mix="), command
    return words[len(head)].removeprefix("mix="), words[len(head) + 1 :]
