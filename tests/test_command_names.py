"""`endo3r synthetic` and `endo3r configs` name themselves as typed in their usage and error lines (they said
`python -m <module>`, a command the user never ran); `python -m <module>` keeps its own name."""

from __future__ import annotations

import pytest

from endo3r import cli, paths
from endo3r.data import synthetic


@pytest.mark.parametrize(
    ("command", "module_main", "module_prog"),
    [
        ("synthetic", synthetic.main, "python -m endo3r.data.synthetic"),
        ("configs", paths.main, "python -m endo3r.paths"),
    ],
)
def test_a_usage_error_names_the_command_in_both_spellings(command, module_main, module_prog, capsys):
    with pytest.raises(SystemExit) as caught:
        cli.main([command, "--no-such-flag"])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: endo3r {command} ") and "python -m" not in err
    with pytest.raises(SystemExit):
        module_main(["--no-such-flag"])
    assert capsys.readouterr().err.startswith(f"usage: {module_prog} ")


def test_configs_names_itself_in_its_error_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    status = cli.main(["configs", "--copy", str(blocker / "sub")])
    assert status == 2
    assert capsys.readouterr().err.startswith("endo3r configs: error: ")
