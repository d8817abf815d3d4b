"""`endo3r <command>`: the one entry point dispatches to every module's main with the same arguments."""

import importlib
import subprocess
import sys

import pytest

from endo3r.cli import COMMANDS, main


def test_every_command_names_a_module_with_a_main():
    for name, (module, _, line) in COMMANDS.items():
        assert callable(importlib.import_module(module).main), name
        assert line


def test_help_lists_every_command_and_unknown_ones_fail(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)
    assert main(["reconstrukt"]) == 2 and "unknown command 'reconstrukt'" in capsys.readouterr().err
    assert main([]) == 2


def test_a_commands_input_error_is_one_line_and_status_2(tmp_path, capsys):
    assert main(["report", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("endo3r report: error:") and "missing" in err and "\n" not in err.strip()
    with pytest.raises(SystemExit) as exit_:  # argparse commands keep their own --help
        main(["export", "--help"])
    assert exit_.value.code == 0


def test_pipeline_commands_get_their_subcommand(tmp_path, capsys):
    # `endo3r status` is `python -m pipeline status`: an unknown mix fails naming it
    assert main(["status", "mix=no_such_mix"]) == 2
    captured = capsys.readouterr()
    assert "configs/mixes/no_such_mix.yaml does not exist" in captured.out + captured.err


def test_runs_as_a_module_without_importing_torch():
    code = "import sys, endo3r.cli as c; c.main(['--help']); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().endswith("False")


@pytest.mark.parametrize(
    ("command", "field"),
    [("check", "  frames: str = ends"), ("eval", "  protocol: str = released"), ("reconstruct", "  ckpt: str | None")],
)
def test_key_value_commands_print_their_options_on_help(command, field, capsys):
    # the promise of `endo3r --help`: each command's own help, exit status 0, no traceback
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: endo3r {command} key=value ...") and field in out  # named as typed


def test_a_misspelt_key_is_one_line_naming_the_closest(capsys):
    assert main(["check", "framez=all"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "unknown key 'framez' (did you mean 'frames'?); valid keys: ['configs_dir'," in err


def test_train_answers_help_with_its_nested_options(capsys):
    assert main(["train", "--help"]) == 0  # train composes its own configs, so it answers without SystemExit
    out = capsys.readouterr().out
    assert out.startswith("usage: endo3r train key=value ...")  # named as typed, not by its module
    # the values that command line would train with (default.yaml, then the exp's file), not the bare dataclass's
    assert "  data.reverse_prob: float = 0.5" in out and "  trainer.max_steps: int = 100000" in out
    assert main(["train", "exp=demo", "--help"]) == 0
    out = capsys.readouterr().out
    assert "  data.reverse_prob: float = 0.0" in out and "  trainer.max_steps: int = 800" in out


def test_reconstruct_module_entry_prints_input_errors_as_one_line(tmp_path, capsys):
    # `make reconstruct` runs `python -m endo3r.reconstruct`, whose entry is `cli`: no traceback for a bad input
    import cv2
    import numpy as np

    from endo3r.reconstruct import cli

    for i in range(2):  # a readable input: the missing checkpoint is what is wrong
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((16, 16, 3), np.uint8))
    assert cli([f"ckpt={tmp_path / 'no_such.pth'}", f"input={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("endo3r.reconstruct: error:") and "no_such.pth" in err
    assert "Traceback" not in err
    assert cli(["ckpt=x"]) == 2  # input= is required
    assert "input" in capsys.readouterr().err


def test_pipeline_commands_read_the_projects_configs_from_any_folder(tmp_path, monkeypatch, capsys):
    # `python -m pipeline` reads ./configs; `endo3r status` means the project's configs wherever it runs
    monkeypatch.chdir(tmp_path)
    assert main(["status", "mix=synthetic", f"cache_root={tmp_path / 'cache'}"]) == 0
    assert "synthetic" in capsys.readouterr().out
    # an explicit --configs-dir still wins
    assert main(["status", "--configs-dir", str(tmp_path / "nowhere"), "mix=synthetic"]) == 2
    captured = capsys.readouterr()
    assert "nowhere" in captured.out + captured.err


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (["demo", "foo"], "endo3r demo: error: override 'foo' must look like key=value (see endo3r demo --help)"),
        (["reconstruct", "bad=1"], "endo3r reconstruct: error: unknown key 'bad'; valid keys: ['ckpt', "),
        (["eval", "x"], "endo3r eval: error: override 'x' must look like key=value (see endo3r eval --help)"),
    ],
)
def test_key_value_errors_name_the_command_once(argv, line, capsys):
    # the message names the command (`endo3r demo: ...`) for library callers; the printed line says it once
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(line) and "\n" not in err
    assert err.count(COMMANDS[argv[0]][0] + ":") == 0


def test_module_entries_name_the_command_once_and_library_errors_keep_it(capsys):
    from endo3r.options import parse_options, run_cli
    from endo3r.reconstruct import ReconstructConfig, cli

    with pytest.raises(ValueError, match=r"^endo3r.reconstruct: unknown key 'bad'"):  # called from Python: named
        parse_options(ReconstructConfig, ["bad=1"], "endo3r.reconstruct")
    assert cli(["bad=1"]) == 2
    assert capsys.readouterr().err.startswith("endo3r.reconstruct: error: unknown key 'bad'; valid keys:")

    def other(argv):  # a message naming something else than the command keeps its name
        raise ValueError("endo3r.reconstructed: not this command's name")

    assert run_cli(other, "endo3r.reconstruct", []) == 2
    assert capsys.readouterr().err.strip() == "endo3r.reconstruct: error: endo3r.reconstructed: not this command's name"


@pytest.mark.parametrize("target", ["status", "prepare-data"])
def test_the_make_targets_of_the_engine_read_endo3r_configs(tmp_path, target):
    # `make status` / `make prepare-data` are `endo3r status` / `endo3r prepare`: a configs copy under
    # ENDO3R_CONFIGS is the one read (train and eval read it too; ./configs would give other pack keys)
    from pathlib import Path

    from endo3r.paths import configs_dir

    repo = Path(__file__).resolve().parents[1]
    copy = tmp_path / "my_configs"
    subprocess.run([sys.executable, "-m", "endo3r.paths", "--copy", str(copy)], check=True, capture_output=True)
    (copy / "mixes" / "synthetic.yaml").unlink()  # the copy lacks the mix that ./configs has
    env = {**__import__("os").environ, "ENDO3R_CONFIGS": str(copy), "ENDO3R_CACHE": str(tmp_path / "cache")}
    args = "--dry-run" if target == "prepare-data" else ""
    done = subprocess.run(
        ["make", "-s", target, f"PY={sys.executable}", "MIX=synthetic", f"ARGS={args}"],
        cwd=repo, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode != 0 and str(copy) in done.stdout + done.stderr
    assert (configs_dir() / "mixes" / "synthetic.yaml").is_file()  # ./configs would have planned it


@pytest.mark.parametrize("module", ["endo3r.cli", "endo3r.demo"])
def test_help_read_through_head_ends_quietly(module):
    # `--help | head -1` may close the pipe before the help is written out: no BrokenPipeError traceback. `true`
    # reads nothing and exits long before the interpreter has started, so the pipe is always closed here.
    import shlex

    line = f"{shlex.quote(sys.executable)} -m {module} --help | true"
    done = subprocess.run(["bash", "-o", "pipefail", "-c", line], capture_output=True, text=True, timeout=60)
    assert "Traceback" not in done.stderr and done.returncode == 0, done.stderr
