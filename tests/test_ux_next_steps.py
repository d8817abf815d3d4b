"""`next:` hints in the form the user can run: `make <target> ARGS=...` in a clone run from its own `.venv`,
`endo3r <cmd>` when the script is on PATH, else `<python> -m <module>` (one rule, `endo3r.cli.uses_make`, for every
hint); the generator's hint names the shipped weights; a training launch says once which checkpoint it resumes."""

import logging
import os
import shlex
import stat
import sys
from pathlib import Path

import pytest
import torch

from endo3r.cli import COMMANDS, display_path, make_target, mix_line, next_command, prepare_line
from tests._hints import REPO, clone_folder

MAKEFILE = """\
PY := .venv/bin/python
view: $(STAMP) ## browse
\t$(PY) -m endo3r.export.view $(ARGS)

# a target adding its own variables is not a plain runner of the command
train: $(STAMP) ## train
\t$(PY) -m endo3r.training.train mix=$(MIX) exp=$(EXP) $(ARGS)
"""


def _path_with(tmp_path: Path, script: bool) -> str:
    """A PATH of one folder holding an executable `endo3r` (or nothing)."""
    folder = tmp_path / ("bin_with" if script else "bin_without")
    folder.mkdir()
    if script:
        exe = folder / "endo3r"
        exe.write_text("#!/bin/sh\n")
        exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    return str(folder)


def test_make_form_in_a_clone_keeps_every_argument_through_both_shells(tmp_path, monkeypatch):
    (tmp_path / "Makefile").write_text(MAKEFILE)
    monkeypatch.setenv("PATH", _path_with(tmp_path, script=True))  # the make form wins even with the script
    # run from another environment, make would create and install .venv first: the script form instead
    assert next_command("view", "outputs/demo", cwd=tmp_path) == "endo3r view outputs/demo"
    (tmp_path / ".venv").symlink_to(sys.prefix)  # this interpreter is the clone's .venv
    args = ["outputs/my clip", "--port", "8080"]
    line = next_command("view", *args, cwd=tmp_path)
    assert line == "make view ARGS=\"'outputs/my clip' --port 8080\""
    # what the user's shell gives make, and what make's recipe shell then gives the command
    make, target, assign = shlex.split(line)
    assert (make, target) == ("make", "view") and assign.startswith("ARGS=")
    assert shlex.split(assign[len("ARGS=") :]) == args
    assert next_command("view", "outputs/demo", cwd=tmp_path) == "make view ARGS=outputs/demo"
    assert next_command("view", cwd=tmp_path) == "make view"
    # make would expand `$HOME` inside ARGS: such an argument gets the script form
    assert next_command("view", "cost$HOME", cwd=tmp_path) == "endo3r view 'cost$HOME'"
    # `train` exists but passes mix=$(MIX) itself: not taken, the script form instead
    assert make_target("train", tmp_path / "Makefile") is None
    assert next_command("train", "mix=a", cwd=tmp_path) == "endo3r train mix=a"


def test_script_form_when_endo3r_is_on_path(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", _path_with(tmp_path, script=True))
    line = next_command("reconstruct", "input=<video>", "ckpt=runs/a b/last.ckpt", cwd=tmp_path)
    assert line == "endo3r reconstruct input=<video> 'ckpt=runs/a b/last.ckpt'"
    assert next_command("report", "outputs/eval/*", cwd=tmp_path) == "endo3r report outputs/eval/*"


def test_a_python_on_path_linking_to_the_base_interpreter_is_not_this_one(tmp_path, monkeypatch):
    """A venv's bin/python links to its base interpreter, which cannot import endo3r: only the same path counts."""
    bin_dir = tmp_path / "base_bin"
    bin_dir.mkdir()
    (bin_dir / "python").symlink_to(Path(sys.executable).resolve())
    monkeypatch.setenv("PATH", str(bin_dir))
    monkeypatch.chdir(tmp_path)
    same = os.path.abspath(sys.executable) == str(bin_dir / "python")
    assert next_command("view", "x").startswith("python -m" if same else f"{sys.executable} -m")


def test_python_module_form_without_the_script(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", _path_with(tmp_path, script=False))
    monkeypatch.chdir(tmp_path)  # the interpreter lies outside it: named by its full path
    assert next_command("view", "outputs/x") == f"{sys.executable} -m endo3r.export.view outputs/x"
    # the engine's commands run through endo3r.cli, which passes the project's configs (`python -m pipeline` reads
    # ./configs), as `endo3r prepare` does
    assert next_command("prepare", "mix=hybrid") == f"{sys.executable} -m endo3r.cli prepare mix=hybrid"
    with pytest.raises(ValueError, match="unknown command 'vew'"):
        next_command("vew")


def test_the_repository_makefile_targets_of_the_hinted_commands():
    makefile = REPO / "Makefile"
    for command in ("view", "export", "reconstruct", "report", "eval", "demo"):
        assert make_target(command, makefile) == command, command
    # their recipes add MIX / EXP (train, check-data) or there is no target (checkpoint, synthetic)
    for command in ("train", "check", "checkpoint", "synthetic"):
        assert make_target(command, makefile) is None, command
    assert set(COMMANDS) >= {"view", "export", "reconstruct", "report", "eval", "demo"}


def test_display_path_is_relative_inside_the_working_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert display_path(tmp_path / "runs" / "last.ckpt") == os.path.join("runs", "last.ckpt")
    assert display_path("/elsewhere/x.pth") == "/elsewhere/x.pth"


@pytest.mark.parametrize("own_venv", [True, False])
def test_mono_generator_hint_runs_the_shipped_weights(own_venv, tmp_path, monkeypatch, capsys):
    from endo3r.data.synthetic import main
    from endo3r.demo import demo_weights_path

    # a clone: run from its own .venv the hint is a make line; from another environment (make would build .venv and
    # install torch first) it runs this interpreter
    monkeypatch.chdir(clone_folder(tmp_path, own_venv))
    monkeypatch.setenv("PATH", _path_with(tmp_path, script=False))
    out = tmp_path / "mono"
    video = main(["--out", str(out), "--layout", "mono", "--frames", "3", "--width", "80", "--height", "64"])
    (hint,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("next: ")]
    words = shlex.split(hint[len("next: ") :])
    if own_venv:
        assert words[:2] == ["make", "reconstruct"] and len(words) == 3
        args = shlex.split(words[2][len("ARGS=") :])
    else:
        assert words[:3] == [sys.executable, "-m", "endo3r.reconstruct"]
        args = words[3:]
    assert args == [f"input={video}", f"ckpt={display_path(demo_weights_path())}", f"out={out / 'reconstruction'}"]
    assert Path(args[1][len("ckpt=") :]).resolve() == demo_weights_path().resolve()
    assert not any("random_init" in a for a in args)


def _save_ckpt(path: Path, step: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"global_step": step, "state_dict": {}}, path)


def test_a_resumed_launch_names_its_checkpoint_once(tmp_path, monkeypatch, caplog):
    import endo3r.training.train as train

    run_dir = tmp_path / "run"
    _save_ckpt(run_dir / "checkpoints" / "last.ckpt", 3)
    # `run` up to the fit: its own choice of the checkpoint (the real function), nothing trained
    monkeypatch.setattr(train, "run", lambda cfg: train.resume_checkpoint(cfg.run_dir))
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="endo3r.training.train"):
        assert train.main(["model=tiny", f"run_dir={run_dir}", "trainer.max_steps=5"]) == 0
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("resume checkpoint:")]
    assert len(lines) == 1 and "last.ckpt at step 3" in lines[0]
    # a finished run: the look-ahead says nothing about resuming (the command prints that it is finished)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="endo3r.training.train"):
        assert train.main(["model=tiny", f"run_dir={run_dir}", "trainer.max_steps=3"]) == 0
    assert not [r for r in caplog.records if r.getMessage().startswith("resume checkpoint:")]


def test_the_prepare_line_is_the_make_target_in_a_clone_run_from_its_venv_and_the_script_elsewhere(
    tmp_path, monkeypatch
):
    clone = clone_folder(tmp_path, own_venv=True)
    args = ["--datasets", "scared", "datasets.scared.source.root=my data"]
    assert prepare_line("hybrid", args, cwd=clone) == (
        "make prepare-data MIX=hybrid ARGS='--datasets scared '\"'\"'datasets.scared.source.root=my data'\"'\"''"
    )
    assert prepare_line("synthetic", cwd=clone) == "make prepare-data MIX=synthetic"
    # outside a clone `make prepare-data` has no rule: the script, with the keys as prepare takes them
    monkeypatch.setenv("PATH", _path_with(tmp_path, script=True))
    line = prepare_line("hybrid", args, cwd=tmp_path)
    assert line == "endo3r prepare mix=hybrid --datasets scared 'datasets.scared.source.root=my data'"
    assert shlex.split(line)[2:] == ["mix=hybrid", *args]
    # make would expand the `$H` of `$HOME` inside ARGS to nothing: in a clone too, such a line is the plain command
    dollar = prepare_line("synthetic", ["datasets.scared.source.root=$HOME/raw"], cwd=clone)
    assert dollar == "endo3r prepare mix=synthetic 'datasets.scared.source.root=$HOME/raw'"
    monkeypatch.setenv("PATH", str(tmp_path / "bin_with") + "_missing")
    assert prepare_line("hybrid", cwd=tmp_path).endswith(" -m endo3r.cli prepare mix=hybrid")


def test_a_clone_without_its_own_venv_gets_every_hint_for_this_interpreter(tmp_path, monkeypatch):
    """`make` there would create .venv and pip-install the project (torch included) before running another install:
    the prepare, check and `next:` lines all name the running interpreter instead, the same rule as `next_command`."""
    clone = clone_folder(tmp_path, own_venv=False)
    monkeypatch.setenv("PATH", _path_with(tmp_path, script=False))
    monkeypatch.chdir(tmp_path)  # the interpreter is named by its path from here: absolute, as it lies elsewhere
    assert make_target("view", clone / "Makefile") == "view"  # the rule exists: only the environment decides
    args = ["--datasets", "scared", "datasets.scared.source.root=my data"]
    line = prepare_line("hybrid", args, cwd=clone)
    assert shlex.split(line) == [sys.executable, "-m", "endo3r.cli", "prepare", "mix=hybrid", *args]
    assert mix_line("check", "hybrid", cwd=clone) == f"{sys.executable} -m endo3r.data.check mix=hybrid"
    assert next_command("view", "outputs/demo", cwd=clone) == f"{sys.executable} -m endo3r.export.view outputs/demo"
    # the same clone run from its own .venv: the make forms
    (clone / ".venv").symlink_to(sys.prefix)
    assert prepare_line("hybrid", cwd=clone) == "make prepare-data MIX=hybrid"
    assert mix_line("check", "hybrid", ["frames=all"], cwd=clone) == "make check-data MIX=hybrid ARGS=frames=all"
    assert next_command("view", "outputs/demo", cwd=clone) == "make view ARGS=outputs/demo"


def test_the_repository_makefile_runs_the_mix_targets_commands():
    """`MIX_TARGETS` names the rules whose recipe runs the command's `python -m` form with `mix=$(MIX)`, then ARGS."""
    from endo3r.cli import MIX_TARGETS, PYTHON_MODULES

    lines = (REPO / "Makefile").read_text().splitlines()
    for command, target in MIX_TARGETS.items():
        (at,) = [i for i, line in enumerate(lines) if line.startswith(f"{target}:")]
        recipe = " ".join(lines[at + 1].split())
        module, lead, _ = COMMANDS[command]
        assert recipe.startswith(" ".join(["$(PY)", "-m", PYTHON_MODULES.get(module, module), *lead])), recipe
        assert "mix=$(MIX)" in recipe and recipe.endswith(" $(ARGS)"), recipe


def test_a_prepare_line_names_a_configs_folder_other_than_the_default(tmp_path, monkeypatch):
    """Followed as printed, a prepare hint about another configs folder must read that folder, not the default one."""
    from endo3r import paths

    monkeypatch.delenv(paths.ENV_VAR, raising=False)
    clone = clone_folder(tmp_path, own_venv=True)
    mine = tmp_path / "my configs"
    assert prepare_line("hybrid", ["--datasets", "scared"], cwd=clone, configs_dir=mine) == (
        f"make prepare-data MIX=hybrid ARGS='--configs-dir '\"'\"'{mine}'\"'\"' --datasets scared'"
    )
    # the default folder, however spelt, goes unnamed: the command reads it anyway
    assert prepare_line("hybrid", cwd=clone, configs_dir=paths.configs_dir() / ".") == "make prepare-data MIX=hybrid"
    monkeypatch.setenv(paths.ENV_VAR, str(mine))  # ENDO3R_CONFIGS names a folder that is not there: name the folder
    assert prepare_line("hybrid", cwd=clone, configs_dir=REPO / "configs").endswith(
        f"--configs-dir {REPO / 'configs'}'"
    )
