"""Every command names itself as typed (`endo3r <command>`) in its usage, help hint and error lines: `endo3r prepare`
used to print `usage: python -m pipeline prepare`, `endo3r check` "(see endo3r.data.check --help)" and `endo3r demo`
`usage: endo3r.demo key=value ...`, commands the user never ran; `python -m <module>` keeps the module's own name,
and `python -m endo3r.cli <command>` (the hints' form without the script on PATH) says that, not `endo3r <command>`."""

from __future__ import annotations

import ast
import importlib
import importlib.util
import runpy
import sys
import warnings
from pathlib import Path

import pytest

from endo3r import cli, paths
from endo3r.options import run_cli
from pipeline import cli as engine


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


KEY_VALUE_COMMANDS = {name for name, (module, _, _) in cli.COMMANDS.items() if not _uses_argparse(module)}


def test_the_key_value_commands_are_the_five_built_on_options():
    assert KEY_VALUE_COMMANDS == {"check", "demo", "eval", "reconstruct", "train"}


def _status(call) -> int:
    try:
        return call()
    except SystemExit as stop:  # argparse exits from inside the command
        return stop.code


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_a_usage_error_names_the_command_in_both_spellings(command, capsys):
    module, lead, _ = cli.COMMANDS[command]
    entry = importlib.import_module(module).main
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


@pytest.mark.parametrize("command", sorted(KEY_VALUE_COMMANDS))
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
    # the dispatcher gives every main prog=: a new command without main(argv, prog=...) would stop with a TypeError
    # under `endo3r <command>` (read from the source: train and checkpoint import torch)
    missing = {n for n, (m, _, _) in cli.COMMANDS.items() if not _main_takes_prog(m)}
    assert missing == set()


def test_configs_names_itself_in_its_error_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    status = cli.main(["configs", "--copy", str(blocker / "sub")])
    assert status == 2
    assert capsys.readouterr().err.startswith("endo3r configs: error: ")
    assert paths.main is importlib.import_module(cli.COMMANDS["configs"][0]).main


def _last_error_line(capsys) -> str:
    return capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("command", sorted(engine.COMMANDS))
def test_the_engine_commands_name_themselves_in_their_own_errors(command, capsys):
    # the engine's own checks (a mix that does not exist) printed a bare `error: ...` under either spelling
    message = "error: config key 'mix=nope': "
    assert cli.main([command, "mix=nope"]) == 2
    line = _last_error_line(capsys)
    assert line.startswith(f"endo3r {command}: {message}") and line.count("error:") == 1, line
    assert engine.main([command, "--configs-dir", str(paths.configs_dir()), "mix=nope"]) == 2
    assert _last_error_line(capsys).startswith(f"python -m pipeline {command}: {message}")


def _run_module_cli(argv: list[str], monkeypatch) -> int:
    """`python -m endo3r.cli <argv>`, in this process: the module run as `__main__`, as the interpreter does."""
    monkeypatch.setattr(sys, "argv", [cli.__file__, *argv])
    with warnings.catch_warnings(), pytest.raises(SystemExit) as stop:
        warnings.simplefilter("ignore", RuntimeWarning)  # runpy: endo3r.cli is imported already, as by the tests
        runpy.run_module("endo3r.cli", run_name="__main__", alter_sys=True)
    return stop.value.code


def test_python_m_endo3r_cli_names_each_command_so(monkeypatch, capsys):
    # it said `usage: endo3r prepare` and `endo3r prepare: error:`, a command that need not be on PATH
    assert _run_module_cli(["prepare", "--bogus"], monkeypatch) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: python -m endo3r.cli prepare ") and " endo3r prepare" not in err, err
    assert err.splitlines()[-1].startswith("python -m endo3r.cli prepare: error: unrecognized arguments: --bogus")
    assert _run_module_cli(["prepare", "mix=nope"], monkeypatch) == 2
    assert _last_error_line(capsys).startswith("python -m endo3r.cli prepare: error: config key 'mix=nope': ")
    assert _run_module_cli(["demo", "nosuchkey=1"], monkeypatch) == 2
    assert _last_error_line(capsys).startswith("python -m endo3r.cli demo: error: unknown key 'nosuchkey'")
    assert _run_module_cli(["prepair"], monkeypatch) == 2
    assert capsys.readouterr().err.startswith("python -m endo3r.cli: unknown command 'prepair'")


@pytest.mark.parametrize("script_on_path", [True, False])
def test_a_message_naming_another_command_spells_it_as_runnable_here(script_on_path, tmp_path, monkeypatch, capsys):
    # report's "expected the out= folder of" said `python -m endo3r.evaluation.evaluate` whatever the user runs
    monkeypatch.chdir(tmp_path)  # no Makefile: the hint is not a make target
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    if script_on_path:
        (bin_dir / "endo3r").write_text("#!/bin/sh\n")
        (bin_dir / "endo3r").chmod(0o755)
    monkeypatch.setenv("PATH", str(bin_dir))  # not this venv's bin/, which holds an endo3r script
    (tmp_path / "runs").mkdir()
    assert cli.main(["report", "runs"]) == 2
    line = _last_error_line(capsys)
    eval_hint = "endo3r eval" if script_on_path else f"{cli._python()} -m endo3r.evaluation.evaluate"
    assert line.endswith(f"(expected the out= folder of `{eval_hint}`)"), line
