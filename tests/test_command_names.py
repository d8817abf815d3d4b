"""Every command names itself as typed (`endo3r <command>`) in its usage, help hint and error lines: `endo3r prepare`
used to print `usage: python -m pipeline prepare`, `endo3r check` "(see endo3r.data.check --help)" and `endo3r demo`
`usage: endo3r.demo key=value ...`, commands the user never ran; `python -m <module>` keeps the module's own name."""

from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

import pytest

from endo3r import cli, paths
from endo3r.options import run_cli

NOT_YET: dict[str, str] = {}
"""Commands whose `main` is still to take `prog=` -> why their tests below fail (strict xfail: they must then pass)."""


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


def _cases(commands):
    """`commands` as pytest params, those of `NOT_YET` marked as failing until their `main` takes `prog=`."""
    return [
        pytest.param(c, marks=pytest.mark.xfail(strict=True, reason=NOT_YET[c])) if c in NOT_YET else c
        for c in sorted(commands)
    ]


KEY_VALUE_COMMANDS = {name for name, (module, _, _) in cli.COMMANDS.items() if not _uses_argparse(module)}


def test_the_key_value_commands_are_the_five_built_on_options():
    assert KEY_VALUE_COMMANDS == {"check", "demo", "eval", "reconstruct", "train"}


def _status(call) -> int:
    try:
        return call()
    except SystemExit as stop:  # argparse exits from inside the command
        return stop.code


@pytest.mark.parametrize("command", _cases(cli.COMMANDS))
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

    assert _status(lambda: cli.main([command, "--help"])) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: endo3r {command} ") and module not in out.splitlines()[0], out
    assert _status(lambda: entry([*lead, "--help"])) == 0
    assert f"endo3r {command}" not in capsys.readouterr().out


@pytest.mark.parametrize("command", _cases(KEY_VALUE_COMMANDS))
def test_a_misspelt_key_names_the_command_in_both_spellings(command, capsys):
    module, lead, _ = cli.COMMANDS[command]
    assert cli.main([command, "nosuchkey=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"endo3r {command}: error: ") and "'nosuchkey'" in err, err
    assert module not in err  # neither the message's lead nor its --help hint says the module

    assert run_cli(importlib.import_module(module).main, module, [*lead, "nosuchkey=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "'nosuchkey'" in err and f"endo3r {command}" not in err, err


@pytest.mark.parametrize(
    ("command", "argv", "message"),
    [
        # the command's own checks start their message with its module's name, for callers from Python
        ("reconstruct", ["input=none", "conf_thresh=-1"], "conf_thresh=-1.0: expected a number >= 0 (the model's"),
        ("demo", ["frames=2"], "frames=2: expected at least 3 (the trajectory is scored by Sim(3))"),
        ("eval", ["dataset=synthetic", "random_init=true", "snippet_length=1"], "snippet_length=1: expected >= 2"),
        # load_network's checks start with the prog they are given: `endo3r eval` from the front end
        ("eval", ["dataset=synthetic"], "ckpt=<file> is required (or random_init=true for a smoke test)"),
    ],
)
def test_a_message_naming_its_command_shows_the_name_once_as_typed(command, argv, message, tmp_path, capsys):
    module, _, _ = cli.COMMANDS[command]
    argv = [*argv, f"out={tmp_path / 'out'}"]  # a refused run writes nothing, and nowhere in the working folder
    spellings = {
        f"endo3r {command}": lambda: cli.main([command, *argv]),
        module: lambda: run_cli(importlib.import_module(module).main, module, argv),  # what `python -m` runs
    }
    for name, call in spellings.items():
        status = call()
        line = capsys.readouterr().err.strip().splitlines()[-1]
        assert status == 2 and line.startswith(f"{name}: error: {message}"), line
        assert line.count("endo3r") == 1, line
    assert not (tmp_path / "out").exists()


def test_every_command_takes_prog():
    # a new command without main(argv, prog=...) would say `python -m <module>` (argparse) or its module's name
    # (key=value) under `endo3r <command>`
    missing = {n for n, (m, _, _) in cli.COMMANDS.items() if not _main_takes_prog(m)}
    assert missing == set(NOT_YET) == set()


def test_configs_names_itself_in_its_error_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    status = cli.main(["configs", "--copy", str(blocker / "sub")])
    assert status == 2
    assert capsys.readouterr().err.startswith("endo3r configs: error: ")
    assert paths.main is importlib.import_module(cli.COMMANDS["configs"][0]).main
