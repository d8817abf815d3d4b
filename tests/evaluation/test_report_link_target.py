"""--out naming a link to a file is refused naming both: the rename that writes the table replaced the link by a
plain file and left the file it pointed at with the previous table."""

from __future__ import annotations

import os

import pytest
from test_report_pins import _summary, _write

from endo3r.cli import main as endo3r
from endo3r.export.staging import check_file_target


def test_report_out_through_a_link_is_refused_and_both_are_left_as_they_were(tmp_path, capsys):
    run = _write(tmp_path / "ev" / "base", _summary())
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "results.md").write_text("previous table\n")
    link = tmp_path / "table.md"
    os.symlink("docs/results.md", link)
    assert endo3r(["report", str(run), "--out", str(link)]) == 2
    err = capsys.readouterr().err
    assert f"--out {link}: is a link to a file (docs/results.md);" in err
    assert f"leave {docs / 'results.md'} as it was: name {docs / 'results.md'} itself, or remove the link" in err
    assert os.readlink(link) == "docs/results.md" and (docs / "results.md").read_text() == "previous table\n"


def test_a_plain_file_is_still_a_target(tmp_path):
    (tmp_path / "t.json").write_text("{}")
    check_file_target(tmp_path / "t.json", "x")
    os.symlink("t.json", tmp_path / "to_t")
    with pytest.raises(ValueError, match=r"to_t: is a link to a file \(t\.json\); x is written beside it"):
        check_file_target(tmp_path / "to_t", "x")
