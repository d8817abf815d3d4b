"""`endo3r <command>` and `python -m endo3r.<module>` end a command alike (`endo3r.cli.run_guarded`): the
`endo3r` form used to print a traceback for a full disk, exit 130 for SIGTERM and add its own "interrupted" line
after the command's last line of what it kept; it then printed that last line under the module's name
(`endo3r.fake: ...` for `endo3r fake`), where its error lines name the command as typed."""

from __future__ import annotations

import errno
import sys
import types

import pytest

from endo3r import cli
from endo3r.cli import Stopped
from endo3r.options import run_cli
from pipeline.stop import Terminated

RAISES = {
    "stopped": (Stopped("endo3r.fake: interrupted after frame 3: the 4 frames so far are in out/", sigterm=True), 143),
    "terminated": (Terminated(), 143),
    "ctrl_c": (KeyboardInterrupt(), 130),
    "disk_full": (OSError(errno.ENOSPC, "No space left on device: out/ (free space, or pass another out=)"), 1),
    "bad_input": (ValueError("endo3r.fake: x=1: expected a folder"), 2),
}


@pytest.fixture
def fake_command(monkeypatch):
    module = types.ModuleType("endo3r.fake")  # the name its messages start with, as a real command's

    def main(argv, prog="endo3r.fake"):  # `endo3r <command>` passes its name, as to every real main
        raise RAISES[argv[0]][0]

    module.main = main
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(cli.COMMANDS, "fake", (module.__name__, (), "a command that fails as asked"))
    return main


@pytest.mark.parametrize("case", sorted(RAISES))
def test_both_forms_give_the_same_status_and_lines(fake_command, case, capsys):
    status = RAISES[case][1]
    assert cli.main(["fake", case]) == status
    endo3r_form = capsys.readouterr().err.splitlines()
    assert run_cli(fake_command, "endo3r.fake", [case]) == status
    module_form = capsys.readouterr().err.splitlines()
    assert len(endo3r_form) == len(module_form) == 1
    if case == "stopped":  # the command's own last line, alone, after the command as it was typed
        assert module_form == [str(RAISES[case][0])]
        assert endo3r_form == ["endo3r fake: interrupted after frame 3: the 4 frames so far are in out/"]
    if case == "bad_input":
        assert module_form == ["endo3r.fake: error: x=1: expected a folder"]
        assert endo3r_form == ["endo3r fake: error: x=1: expected a folder"]
    if case == "disk_full":
        assert "No space left on device" in endo3r_form[0] and "error:" in endo3r_form[0]


def test_an_other_os_error_is_not_hidden(fake_command, monkeypatch):
    other = OSError(errno.EIO, "input/output error")

    def main(argv, prog="endo3r.fake"):
        raise other

    monkeypatch.setattr(sys.modules["endo3r.fake"], "main", main)
    with pytest.raises(OSError, match="input/output"):
        cli.main(["fake"])


def test_the_guard_imports_no_torch():
    """`endo3r status` / `gc` go through run_guarded: the guard must not import torch (Stopped lived in
    endo3r.options, which does)."""
    import subprocess

    code = "import sys; from endo3r.cli import run_guarded; run_guarded(lambda: 0, 'x'); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
