"""`pipeline prepare` takes SIGTERM as Ctrl-C through `stop.sigterm_as_ctrl_c`, with pycolmap imported first: a unit
that imports it later (Endomapper's COLMAP models, rectify's undistortion) would otherwise replace the handler with
pycolmap's own, which dumps a C++ stack and kills the process. status and gc never import it (~0.15 s)."""

from __future__ import annotations

import subprocess
import sys

import pytest

SCRIPT = """
import signal, sys
from pipeline import cli, stop
try:
    cli.main([{command!r}, "--help"])
except SystemExit:
    pass
print("pycolmap" in sys.modules, signal.getsignal(signal.SIGTERM) is stop.on_sigterm)
"""


@pytest.mark.parametrize(("command", "imported"), [("prepare", True), ("status", False), ("gc", False)])
def test_prepare_imports_pycolmap_before_taking_sigterm(command, imported):
    pytest.importorskip("pycolmap")
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT.format(command=command)], capture_output=True, text=True, check=True
    )
    assert done.stdout.split()[-2:] == [str(imported), "False"]  # the handler is put back when the command ends
