"""Every command whose `main` takes `prog=` names itself as typed (`endo3r <command>`) in its usage, help hint and
error lines: `endo3r prepare` used to print `usage: python -m pipeline prepare` and `endo3r check` "(see
endo3r.data.check --help)", commands the user never ran; `python -m <module>` keeps the module's own name."""

from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

import pytest

from endo3r import cli, paths


def _source(module: str) -> ast.Module:
    """A command module's syntax tree, read without importing it (train and checkpoint import torch)."""
    return ast.parse(Path(importlib.util.find_spec(module).origin).read_text())


def _main_takes_prog(module: str) -> bool:
    (main,) = [n for n in _source(module).body if isinstance(n, ast.FunctionDef) and n.name == "main"]
    return "prog" in [a.arg for a in main.args.args + main.args.kwonlyargs]


def _uses_argparse(module: str) -> bool:
    return any(
        isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "ArgumentParser"
        for n in ast.walk(_source(module))
    )


PROG_COMMANDS = sorted(name for name, (module, _, _) in cli.COMMANDS.items() if _main_takes_prog(module))


def test_the_commands_that_name_themselves_as_typed():
    assert set(PROG_COMMANDS) >= {"check", "configs", "export", "gc", "prepare", "report", "status", "synthetic"}


def _status(call) -> int:
    try:
        return call()
    except SystemExit as stop:  # argparse exits from inside the command
        return stop.code


@pytest.mark.parametrize("command", PROG_COMMANDS)
def test_a_usage_error_names_the_command_in_both_spellings(command, capsys):
    module, lead, _ = cli.COMMANDS[command]
    entry = importlib.import_module(module).main
    assert cli.takes_prog(entry)  # what the dispatcher reads agrees with the source read above
    assert _status(lambda: cli.main([command, "--no-such-flag"])) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith(f"endo3r {command}: error: ")
    assert "python -m" not in err and module not in err, err

    python_m = _status(lambda: cli.run_guarded(lambda: entry([*lead, "--no-such-flag"]), module))  # as run_cli
    err = capsys.readouterr().err
    assert python_m == 2 and f"endo3r {command}" not in err, err


def test_every_argparse_command_takes_prog():
    # a new argparse command without main(argv, prog=...) would say `python -m <module>` under `endo3r <command>`
    missing = {n for n, (m, _, _) in cli.COMMANDS.items() if _uses_argparse(m) and not _main_takes_prog(m)}
    assert missing == set()


def test_configs_names_itself_in_its_error_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    status = cli.main(["configs", "--copy", str(blocker / "sub")])
    assert status == 2
    assert capsys.readouterr().err.startswith("endo3r configs: error: ")
    assert paths.main is importlib.import_module(cli.COMMANDS["configs"][0]).main
