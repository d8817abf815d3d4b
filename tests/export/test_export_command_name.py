"""The argparse commands (export, view, report) name themselves as the user typed them: `endo3r export ...` used to
print `usage: python -m endo3r.export.scene` and `python -m endo3r.export.scene: error: ...`, a command the user
never ran; `python -m <module>` (what `make export` runs) keeps that name."""

from __future__ import annotations

import pytest

import endo3r.evaluation.report as report
import endo3r.export.scene as scene
import endo3r.export.view as view
from endo3r import cli

MODULE_PROGS = {
    "export": (scene.main, "python -m endo3r.export.scene"),
    "view": (view.main, "python -m endo3r.export.view"),
    "report": (report.main, "python -m endo3r.evaluation.report"),
}


@pytest.mark.parametrize("command", sorted(MODULE_PROGS))
def test_a_usage_error_names_the_command_in_both_spellings(command, capsys):
    module_main, module_prog = MODULE_PROGS[command]
    with pytest.raises(SystemExit) as caught:
        cli.main([command, "x", "--no-such-flag"])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: endo3r {command} ") and "python -m" not in err
    assert err.splitlines()[-1] == f"endo3r {command}: error: unrecognized arguments: --no-such-flag"

    with pytest.raises(SystemExit) as caught:
        module_main(["x", "--no-such-flag"])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: {module_prog} ")
    assert err.splitlines()[-1] == f"{module_prog}: error: unrecognized arguments: --no-such-flag"


@pytest.mark.parametrize("command", ["export", "view"])
def test_a_bad_folder_is_one_line_naming_the_command_in_both_spellings(command, tmp_path, capsys):
    missing = tmp_path / "no_such_run"
    line = f"{missing}: not a folder (expected the out= folder of endo3r.reconstruct)"
    with pytest.raises(SystemExit) as caught:
        cli.main([command, str(missing)])
    assert caught.value.code == 2
    assert capsys.readouterr().err == f"endo3r {command}: error: {line}\n"

    module_main, module_prog = MODULE_PROGS[command]
    with pytest.raises(SystemExit) as caught:
        module_main([str(missing)])
    assert caught.value.code == 2
    assert capsys.readouterr().err == f"{module_prog}: error: {line}\n"


def test_an_interrupted_export_names_the_command_as_typed(tmp_path, monkeypatch, capsys):
    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(scene, "export_scene", ctrl_c)
    with pytest.raises(SystemExit) as caught:
        cli.main(["export", str(tmp_path)])
    assert caught.value.code == 130
    assert capsys.readouterr().err == "endo3r export: interrupted; rerun the same command to export again\n"


def test_only_a_main_with_a_prog_keyword_is_given_one():
    assert cli.takes_prog(scene.main) and cli.takes_prog(report.main) and cli.takes_prog(view.main)
    assert not cli.takes_prog(lambda argv: 0) and not cli.takes_prog(print)
