"""--out / --csv naming a FIFO, a device or a socket are refused naming it, before anything is printed: the table is
written beside the target and renamed into its place, which replaced a FIFO by a plain file (and, run as root,
`--out /dev/null` left a plain file at /dev/null). A file above the target, where its folder should be, is named as
the reason ("create it first" cannot be done). A RUN_DIR that is a FIFO, or holds a folder named summary.json, is
named as what it is, where the report said "no such folder" / "no summary.json"."""

from __future__ import annotations

import os
import socket
import stat

import pytest
from test_report_pins import _summary, _write

from endo3r.cli import main as endo3r


@pytest.fixture
def run(tmp_path):
    return _write(tmp_path / "ev" / "base", _summary())


@pytest.mark.parametrize("flag", ["--out", "--csv"])
def test_a_fifo_at_the_target_is_refused_and_left_a_fifo(run, tmp_path, flag, capsys):
    fifo = tmp_path / "table.fifo"
    os.mkfifo(fifo)
    assert endo3r(["report", str(run), flag, str(fifo)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""  # refused before the table is printed
    table = "Markdown" if flag == "--out" else "CSV"
    assert captured.err == (
        f"endo3r report: error: {flag} {fifo}: is a FIFO (named pipe); expected a regular file or nothing there, for "
        f"the {table} table (written beside it, then renamed into its place)\n"
    )
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)


def test_a_link_to_a_fifo_and_a_socket_are_refused_naming_what_they_are(run, tmp_path, capsys):
    os.mkfifo(tmp_path / "pipe")
    os.symlink("pipe", tmp_path / "latest.md")
    assert endo3r(["report", str(run), "--out", str(tmp_path / "latest.md")]) == 2
    assert "latest.md: is a link to a FIFO (named pipe) (pipe); expected a regular file" in capsys.readouterr().err
    sock = socket.socket(socket.AF_UNIX)
    try:
        sock.bind(str(tmp_path / "s.csv"))
        assert endo3r(["report", str(run), "--csv", str(tmp_path / "s.csv")]) == 2
    finally:
        sock.close()
    assert "s.csv: is a socket; expected a regular file" in capsys.readouterr().err


def test_a_plain_file_and_a_link_to_nothing_are_still_replaced(run, tmp_path, capsys):
    (tmp_path / "table.md").write_text("previous table\n")
    os.symlink(tmp_path / "gone.csv", tmp_path / "table.csv")  # only a name: the rename replaces the link
    assert endo3r(["report", str(run), "--out", str(tmp_path / "table.md"), "--csv", str(tmp_path / "table.csv")]) == 0
    assert (tmp_path / "table.md").read_text() == capsys.readouterr().out
    assert (tmp_path / "table.csv").read_text().startswith("dataset,method,") and not (tmp_path / "gone.csv").exists()


@pytest.mark.parametrize("below", ["x.md", "sub/x.md"])
def test_a_file_where_the_targets_folder_should_be_is_named(run, tmp_path, below, capsys):
    (tmp_path / "notes").write_text("x")
    target = tmp_path / "notes" / below
    assert endo3r(["report", str(run), "--out", str(target)]) == 2
    assert capsys.readouterr().err == (
        f"endo3r report: error: --out {target}: {tmp_path / 'notes'} is a file, expected a folder ({target.parent} "
        "holds the table)\n"
    )


def test_a_run_dir_that_is_a_fifo_or_holds_a_folder_named_summary_json_is_named(tmp_path, capsys):
    os.mkfifo(tmp_path / "ev.fifo")
    assert endo3r(["report", str(tmp_path / "ev.fifo")]) == 2  # it said "no such folder"
    assert capsys.readouterr().err == (
        f"endo3r report: error: {tmp_path / 'ev.fifo'}: is a FIFO (named pipe) (expected an evaluation output folder "
        "with summary.json)\n"
    )
    (tmp_path / "run" / "summary.json").mkdir(parents=True)
    assert endo3r(["report", str(tmp_path / "run")]) == 2  # it said "no summary.json in this folder or below it"
    assert capsys.readouterr().err == (
        f"endo3r report: error: {tmp_path / 'run' / 'summary.json'}: is a folder, expected the evaluation's summary "
        "file\n"
    )
