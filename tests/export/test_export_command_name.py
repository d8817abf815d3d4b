"""export and view name themselves as the user typed them in their error lines: `endo3r export ...` used to print
`python -m endo3r.export.scene: error: ...`, a command the user never ran; `python -m <module>` (what `make export`
runs) keeps that name. Their usage lines are checked with every command's in tests/test_command_names.py."""

from __future__ import annotations

import pytest

import endo3r.export.scene as scene
import endo3r.export.view as view
from endo3r import cli

MODULE_PROGS = {
    "export": (scene.main, "python -m endo3r.export.scene"),
    "view": (view.main, "python -m endo3r.export.view"),
}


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
