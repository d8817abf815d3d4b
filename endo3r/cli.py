"""`endo3r <command> [key=value ...]`: one entry point for every command of the project (installed by pip).

Each command is the module a `python -m ...` / `make` target runs, with the same arguments:

    endo3r demo [frames=24 seed=100 ...]                 python -m endo3r.demo
    endo3r check mix=hybrid [frames=all]                 python -m endo3r.data.check
    endo3r prepare mix=hybrid [--datasets a,b ...]       python -m pipeline prepare
    endo3r status mix=hybrid | endo3r gc [--yes]         python -m pipeline status | gc
    endo3r train mix=hybrid exp=base [key=value ...]     python -m endo3r.training.train
    endo3r eval dataset=scared_test ckpt=...             python -m endo3r.evaluation.evaluate
    endo3r report outputs/eval/* [--out table.md]        python -m endo3r.evaluation.report
    endo3r reconstruct input=clip.mp4 ckpt=... out=...   python -m endo3r.reconstruct
    endo3r export OUT --to colmap,nerfstudio             python -m endo3r.export.scene
    endo3r view OUT [--port 8080]                        python -m endo3r.export.view
    endo3r synthetic --out DIR --layout scared           python -m endo3r.data.synthetic
    endo3r checkpoint last.ckpt mine.pth                 python -m endo3r.export.checkpoint

Commands are imported only when run, so `endo3r --help` costs no torch import. Every command's `main` takes a
`prog` keyword and is given `endo3r <command>` (`python -m endo3r.cli <command>` when the dispatcher runs so, the
form the hints print without the script on PATH), so its usage, help and error lines name it as the user typed it;
`python -m` leaves the module's default (`python -m <module>` for argparse, the module's name for the key=value
commands). A key=value command's own checks still start their messages with its module's name, for callers
from Python; `error_line` drops that name from the printed line, so `endo3r demo` never says `endo3r.demo`.
"""

from __future__ import annotations

import functools
import importlib
import os
import re
import shlex
import shutil
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

COMMANDS: dict[str, tuple[str, tuple[str, ...], str]] = {
    "demo": ("endo3r.demo", (), "reconstruct a synthetic clip with the shipped tiny model (CPU, no downloads)"),
    "prepare": ("pipeline.cli", ("prepare",), "run the data-prep stages of a mix (cached, resumable)"),
    "status": ("pipeline.cli", ("status",), "dataset x stage: cached / partial / stale / missing"),
    "gc": ("pipeline.cli", ("gc",), "list (--yes: delete) cache folders no mix reaches"),
    "train": ("endo3r.training.train", (), "train on a prepared mix into runs/<mix>/<exp> (reruns resume)"),
    "eval": ("endo3r.evaluation.evaluate", (), "depth and pose protocols of a checkpoint on a dataset"),
    "report": ("endo3r.evaluation.report", (), "the paper's tables from evaluation runs"),
    "reconstruct": ("endo3r.reconstruct", (), "online reconstruction of a video, folder or live source"),
    "export": ("endo3r.export.scene", (), "a reconstruction folder to COLMAP / nerfstudio"),
    "view": ("endo3r.export.view", (), "browse a reconstruction folder in 3D in the browser (viser)"),
    "check": ("endo3r.data.check", (), "read-only check of a mix's raw datasets before prepare (exit 1 on problems)"),
    "synthetic": ("endo3r.data.synthetic", (), "render a synthetic sequence in a real dataset's layout"),
    "checkpoint": ("endo3r.export.checkpoint", (), "a training last.ckpt to the released {'model': ...} file"),
    "configs": ("endo3r.paths", (), "print the configs folder in use (--copy DIR: a copy to edit, for ENDO3R_CONFIGS)"),
}
"""Command -> (module with `main(argv)`, leading arguments, one-line help)."""

PATH_ERRORS = (FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError)
"""OS errors that mean a path the user named cannot be used (out= is a file, a folder in the way, no access to an
input): exit 2. The same classes raised writing an output (`endo3r.export.staging.is_output_error`: a folder that
lost its write permission mid-run) are the machine's errors, as a full disk is: exit 1."""


def error_line(prog: str, err: BaseException, own_prog: str | None = None) -> str:
    """The one line a command prints for an input error: `<prog>: error: <message>`.

    Messages name their command themselves (`endo3r.demo: unknown key ...`), so they stay clear when the function
    that raised them is called from Python; printed after `<prog>: error:`, that leading name would say the command
    twice. It is dropped there, only where the message starts with exactly `<own_prog>: ` or `<prog>: ` (the name
    a command given `prog=` starts its option errors with: `endo3r check: unknown key ...`).

    Args:
        prog: the command as the user typed it (`endo3r demo`, `endo3r.reconstruct`).
        err: the error.
        own_prog: the name the command's messages start with (its module: `endo3r.demo`); None: `prog`.

    Returns:
        The line, without a newline.
    """
    return f"{prog}: error: {_unnamed_message(err, prog, own_prog)}"


def _unnamed_message(err: BaseException, prog: str, own_prog: str | None) -> str:
    """`err`'s message without the command's own leading name (`error_line`), for a line that starts with `prog`."""
    message = str(err)
    for lead in dict.fromkeys((f"{own_prog or prog}: ", f"{prog}: ")):
        if message.startswith(lead) and len(message) > len(lead):
            return message[len(lead) :]
    return message


def error_status(err: BaseException) -> int | None:
    """The exit status of an error a command prints as one line, or None for one that is a bug (a traceback).

    1: the machine's errors of writing an output (`endo3r.export.staging.OUTPUT_ERRNOS`: a full disk, a read-only
    file system, a lost write permission), whatever their class: one that `output_error` marked, or any OSError with
    such an errno that is not of `PATH_ERRORS`. 2: input errors (a bad option, a missing file, broken raw data, a
    path of `PATH_ERRORS` the user named).
    """
    from endo3r.data.schema import DataError  # lazy: `endo3r --help` imports no command
    from endo3r.export.staging import OUTPUT_ERRNOS, is_output_error

    # the mark first: an EACCES while writing out= is a PermissionError too, and would read as a bad path
    if isinstance(err, OSError) and err.errno in OUTPUT_ERRNOS:
        if is_output_error(err) or not isinstance(err, PATH_ERRORS):
            return 1
    if isinstance(err, (ValueError, FileNotFoundError, DataError, *PATH_ERRORS)):
        return 2
    return None


class Stopped(KeyboardInterrupt):
    """Ctrl-C or SIGTERM, raised again by a command after it kept what it had: its message is the command's last line
    (what was kept, where), which `run_guarded` prints in place of its own, exiting with `status` (130, or 143 for
    SIGTERM: what the shell reports for a process those signals ended, so `make a && make b` stops). Defined here,
    not beside the commands: `run_guarded` catches it for every command, and `endo3r status` must not import torch."""

    def __init__(self, message: str, sigterm: bool = False):
        super().__init__(message)
        self.status = 143 if sigterm else 130


def run_guarded(call: Callable[[], Any], prog: str, own_prog: str | None = None) -> int:
    """Run a command's entry point as a shell command, `call()`, and return its exit status.

    Input errors (a bad option, a missing file, broken raw data) print one line and give 2 instead of a traceback;
    the machine's errors of writing an output (a full disk, a read-only file system) one line and 1 (`error_status`);
    Ctrl-C 130 and SIGTERM 143 (what the shell reports for a process those signals end, so `make a && make b`
    stops), with the command's own last line where it kept something (`Stopped`, after `<prog>: `
    as `error_line` puts a message). `python -m endo3r.<module>` (`endo3r.options.run_cli`) and `endo3r <command>`
    both go through here, so the two forms of a command end alike. `prog` and `own_prog` as in `error_line`.
    """
    from endo3r.data.schema import DataError  # lazy: `endo3r --help` imports no command
    from pipeline.stop import Terminated

    try:
        result = call()
    except (ValueError, DataError, OSError) as err:
        status = error_status(err)
        if status is None:  # not the user's nor the machine's: the traceback is what finds the bug
            raise
        print(error_line(prog, err, own_prog), file=sys.stderr)
        return status
    except Stopped as err:
        print(f"{prog}: {_unnamed_message(err, prog, own_prog)}", file=sys.stderr)
        return err.status
    except KeyboardInterrupt as err:  # how a user stops a command, not a bug (writers keep final names whole)
        terminated = isinstance(err, Terminated)
        how = "terminated (SIGTERM)" if terminated else "interrupted"
        print(f"{prog}: {how}; rerun the same command to start again or resume", file=sys.stderr)
        return 143 if terminated else 130
    return result if isinstance(result, int) else 0


PYTHON_MODULES = {"pipeline.cli": "endo3r.cli"}
"""Modules whose `python -m` form is another name: the engine's commands run as `endo3r.cli`'s, which passes the
project's configs folder (`python -m pipeline` reads ./configs, whatever ENDO3R_CONFIGS or the install says)."""

MIX_TARGETS = {"prepare": "prepare-data", "check": "check-data"}
"""Commands whose Makefile target passes `mix=$(MIX)` itself (so `make_target` does not take it) -> the target."""

_PLAIN_ARG = re.compile(r"[\w@%+=:,./<>*-]+")  # needs no shell quoting; `<id>` placeholders and globs stay readable
_MAKE_PLAIN = re.compile(r"[\w@%+=:,./-]+")  # one word no shell expands: ARGS=<it> needs no quotes
_TARGET = re.compile(r"^([A-Za-z0-9_.-]+)\s*:(?!=)")  # a rule's first line (not a `:=` assignment)


def _shell_arg(arg: str) -> str:
    return arg if _PLAIN_ARG.fullmatch(arg) else shlex.quote(arg)


def make_target(command: str, makefile: str | Path = "Makefile") -> str | None:
    """The Makefile target that runs `command` with nothing but `$(ARGS)` after its own arguments, if there is one.

    A target whose recipe adds other variables (`train`: `mix=$(MIX) exp=$(EXP)`) is not taken: a hint written as
    `make train ARGS="mix=..."` would pass the key twice.

    Args:
        command: a `COMMANDS` name (`reconstruct`, `view`, ...).
        makefile: the Makefile to read.

    Returns:
        The target's name, or None (no such Makefile, or no target runs exactly that command).
    """
    if command not in COMMANDS:
        raise ValueError(f"unknown command {command!r}; expected one of {sorted(COMMANDS)}")
    try:
        lines = Path(makefile).read_text(errors="replace").splitlines()
    except OSError:
        return None
    module, lead, _ = COMMANDS[command]
    wanted = " ".join(["$(PY)", "-m", module, *lead, "$(ARGS)"])
    target = None
    for line in lines:
        rule = _TARGET.match(line)
        if rule:
            target = rule.group(1)
        elif line.startswith("\t") and target is not None:
            if " ".join(line.split()) == wanted:
                return target
        elif line.strip() and not line.startswith("#"):
            target = None
    return None


def _python() -> str:
    """How to name this interpreter in a hint: `python` when that is what PATH finds, else its path (relative to the
    working folder when inside it, e.g. `.venv/bin/python`)."""
    exe = Path(sys.executable)
    found = shutil.which("python")
    # the link itself, not its target: a venv's bin/python links to a base interpreter that cannot import endo3r
    if found and os.path.abspath(found) == os.path.abspath(exe):
        return "python"
    try:
        return str(exe.relative_to(Path.cwd()))
    except ValueError:
        return str(exe)


def _runs_from(venv: Path) -> bool:
    """Whether this interpreter is the one of the virtual environment `venv` (the Makefile's default)."""
    try:
        return Path(sys.prefix).resolve() == venv.resolve()
    except OSError:
        return False


def display_path(path: str | Path) -> str:
    """`path` as a hint shows it: relative to the working folder when it lies inside it, else as given."""
    p = Path(path)
    if p.is_absolute():
        try:
            return str(p.relative_to(Path.cwd()))
        except ValueError:
            pass
    return str(p)


def uses_make(target: str | None, words: str, cwd: str | Path | None = None) -> bool:
    """Whether a hint is written as `make <target> ...` (else `endo3r <command>` / `<python> -m <module>`): the one
    rule of every `next:` line and hint.

    Make only where `target` is a rule of the working folder's Makefile and this interpreter is that folder's own
    `.venv`: from any other environment `make` would first create `.venv` and pip-install the project (torch
    included) and then run that install, not the one the user ran. Never when the argument words hold a `$`, which
    make expands inside ARGS (`$HOME` would lose its `$H`).

    Args:
        target: the Makefile target running the command (`make_target`, `MIX_TARGETS`), None where there is none.
        words: the arguments as the line will show them.
        cwd: the folder the user runs it from; None = the current one.
    """
    return target is not None and "$" not in words and _runs_from(Path(cwd or os.getcwd()) / ".venv")


def _plain_form(command: str, rendered: str) -> str:
    """`endo3r <command> ...` when the script is on PATH, else `<python> -m <module> ...` of this interpreter."""
    module, lead, _ = COMMANDS[command]
    if shutil.which("endo3r"):
        head = f"endo3r {command}"
    else:
        head = " ".join([_python(), "-m", PYTHON_MODULES.get(module, module), *lead])
    return f"{head} {rendered}" if rendered else head


def next_command(command: str, *args: str, cwd: str | Path | None = None) -> str:
    """A project command as the user can run it from here, for `next:` hints.

    `make <target> ARGS="..."` where `uses_make` says so (the working folder's Makefile has a target running the
    command and this interpreter is the folder's own `.venv`), else `endo3r <command> ...` when the `endo3r` script
    is on PATH, else `<python> -m <module> ...` (after `make install` the script sits in .venv/bin, which need not be
    on PATH).

    Args:
        command: a `COMMANDS` name.
        *args: the command's arguments, unquoted (each is quoted for the shell as needed; `<id>`-style placeholders
            and `*` globs are left as written).
        cwd: the folder the user runs it from; None = the current one.

    Returns:
        One shell command line.

    Raises:
        ValueError: an unknown command.
    """
    if command not in COMMANDS:
        raise ValueError(f"unknown command {command!r}; expected one of {sorted(COMMANDS)}")
    rendered = " ".join(_shell_arg(str(a)) for a in args)
    target = make_target(command, Path(cwd or os.getcwd()) / "Makefile")
    if uses_make(target, rendered, cwd):
        if not rendered:
            return f"make {target}"
        # make hands ARGS to a shell again, so the words keep their quoting inside the outer quotes
        if _MAKE_PLAIN.fullmatch(rendered):
            outer = rendered
        elif not re.search(r'["$`\\]', rendered):
            outer = f'"{rendered}"'
        else:
            outer = shlex.quote(rendered)
        return f"make {target} ARGS={outer}"
    return _plain_form(command, rendered)


def configs_arguments(configs_dir: str | Path | None) -> list[str]:
    """`["--configs-dir", <configs_dir>]` for a printed check or prepare command when `configs_dir` is not the
    folder those commands read by default (`endo3r.paths.configs_dir()`), else [] (also for None): without it the
    command would read the default configs instead of the ones the hint is about."""
    if configs_dir is None:
        return []
    from endo3r.paths import configs_dir as default_configs

    try:
        default = default_configs().resolve()
    except (ValueError, FileNotFoundError):  # no default to fall back on: the folder must be named
        default = None
    return [] if Path(configs_dir).resolve() == default else ["--configs-dir", str(configs_dir)]


def mix_line(
    command: str,
    mix: str,
    args: Iterable[str] = (),
    cwd: str | Path | None = None,
    configs_dir: str | Path | None = None,
) -> str:
    """A `MIX_TARGETS` command of `mix` with the arguments `args` (after `--configs-dir` when `configs_dir` is not
    the default folder: `configs_arguments`), as the user can run it from here: `make <target> MIX=<mix> ARGS='...'`
    where `uses_make` says so (the recipe passes mix= itself, so `next_command` cannot build it), else `endo3r
    <command> mix=<mix> ...`, or `<python> -m endo3r.cli <command> ...` without the script on PATH."""
    args = [*configs_arguments(configs_dir), *(str(a) for a in args)]
    target = MIX_TARGETS[command]
    try:
        lines = (Path(cwd or os.getcwd()) / "Makefile").read_text(errors="replace").splitlines()
    except OSError:
        lines = []
    if not any((m := _TARGET.match(line)) and m.group(1) == target for line in lines):
        target = None
    make_args = shlex.quote(shlex.join(args)) if args else ""
    if uses_make(target, make_args, cwd):
        return f"make {target} MIX={mix}" + (f" ARGS={make_args}" if args else "")
    return _plain_form(command, " ".join([shlex.quote(f"mix={mix}"), *(_shell_arg(a) for a in args)]))


def prepare_line(
    mix: str, args: Iterable[str] = (), cwd: str | Path | None = None, configs_dir: str | Path | None = None
) -> str:
    """The prepare command of `mix` with the prepare arguments `args`, reading `configs_dir` (None: the default
    folder), as the user can run it from here (`mix_line`): `make prepare-data MIX=<mix> ARGS='...'` in a clone run
    from its own `.venv`, else `endo3r prepare mix=<mix> ...`, or `<python> -m endo3r.cli prepare ...` without the
    script on PATH."""
    return mix_line("prepare", mix, args, cwd, configs_dir)


FRONT_END = "endo3r"
"""The front end as the `endo3r` script runs it; `python -m endo3r.cli` names itself `MODULE_FRONT_END`."""
MODULE_FRONT_END = "python -m endo3r.cli"
"""The front end as the hints spell it where the script is not on PATH (`_plain_form`, `PYTHON_MODULES`)."""


def usage(front_end: str = FRONT_END) -> str:
    """The help text: every command with its line, `front_end` (`FRONT_END`, `MODULE_FRONT_END`) as typed."""
    width = max(map(len, COMMANDS))
    lines = [f"usage: {front_end} <command> [arguments]  (the command's own help: {front_end} <command> --help)", ""]
    lines += [f"  {name:<{width}}  {line}" for name, (_, _, line) in COMMANDS.items()]
    return "\n".join(lines)


def print_help(text: str) -> None:
    """Print a command's help on stdout; a reader that closes the pipe early (`--help | head`) is not an error."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        # Python would report the pipe again when it flushes stdout at exit: point stdout at /dev/null first
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def main(argv: list[str] | None = None, front_end: str = FRONT_END) -> int:
    """Dispatch to the command's `main`; returns the exit status (2 for a usage or input error).

    `front_end` is how the user ran this dispatcher: `endo3r` (the script), or `python -m endo3r.cli`
    (`MODULE_FRONT_END`, what the hints say without the script on PATH); a command then names itself
    `<front_end> <command>` in its usage, help and error lines."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print_help(usage(front_end))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        from pipeline.config import did_you_mean  # here: `endo3r --help` needs no omegaconf

        print(
            f"{front_end}: unknown command {name!r}{did_you_mean(name, COMMANDS)}\n\n{usage(front_end)}",
            file=sys.stderr,
        )
        return 2
    module, lead, _ = COMMANDS[name]
    prog = f"{front_end} {name}"
    # its argparse usage and own lines would otherwise say `python -m <module>` (or the module's name)
    entry = functools.partial(importlib.import_module(module).main, prog=prog)
    if module == "pipeline.cli" and not any(a == "--configs-dir" or a.startswith("--configs-dir=") for a in rest):
        # the engine knows nothing of this project and reads ./configs by default; `endo3r prepare` means the
        # project's configs wherever it runs from (a clone's configs/, a wheel's copy, or ENDO3R_CONFIGS, whose
        # misuse, e.g. a file, is an input error like any other)
        from endo3r.paths import configs_dir

        def call():
            return entry([*lead, "--configs-dir", display_path(configs_dir()), *rest])  # relative: a short resume line
    else:

        def call():
            return entry([*lead, *rest])

    return run_guarded(call, prog, module)  # a module's messages start with its name


if __name__ == "__main__":
    sys.exit(main(front_end=MODULE_FRONT_END))
