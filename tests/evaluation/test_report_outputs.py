"""Where `python -m endo3r.evaluation.report` writes: --out / --csv are written whole through a temporary name,
and a folder, a missing folder above the file, a file the report reads, or one summary reached twice are refused
with a message before anything is printed or written."""

from __future__ import annotations

import os

import pytest
from test_report_pins import _summary, _write

from endo3r.evaluation import report
from endo3r.evaluation.report import main


@pytest.fixture
def run(tmp_path):
    return _write(tmp_path / "ev" / "base", _summary())


def test_out_and_csv_are_written_whole_through_a_temporary_beside_them(run, tmp_path, monkeypatch):
    md, table = tmp_path / "table.md", tmp_path / "table.csv"
    md.write_text("previous table\n")
    renames = []
    replace = os.replace

    def spy(src, dst):
        renames.append((os.path.dirname(src), os.path.basename(dst)))
        replace(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    text = main([str(run), "--out", str(md), "--csv", str(table)])
    assert md.read_text() == text and table.read_text().startswith("dataset,method,")
    assert renames == [(str(tmp_path), "table.md"), (str(tmp_path), "table.csv")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev", "table.csv", "table.md"]  # no temporary left


def test_a_failed_write_leaves_the_previous_table_whole(run, tmp_path, monkeypatch):
    md = tmp_path / "table.md"
    md.write_text("previous table\n")

    def refuse(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OSError, match="disk full"):
        main([str(run), "--out", str(md)])
    assert md.read_text() == "previous table\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev", "table.md"]


@pytest.mark.parametrize("flag", ["--out", "--csv"])
def test_a_folder_as_the_output_file_is_refused_naming_it(run, tmp_path, capsys, flag):
    with pytest.raises(ValueError, match=rf"{flag} {tmp_path / 'ev'}: is a folder, expected the name of the file"):
        main([str(run), flag, str(tmp_path / "ev")])
    assert capsys.readouterr().out == ""  # refused before the table is printed


@pytest.mark.parametrize("flag", ["--out", "--csv"])
def test_a_missing_folder_above_the_output_file_is_refused_not_created(run, tmp_path, flag):
    target = tmp_path / "nonexist" / "deeper" / "x.csv"
    with pytest.raises(ValueError, match=rf"{flag} {target}: no folder {tmp_path / 'nonexist' / 'deeper'}"):
        main([str(run), flag, str(target)])
    assert not (tmp_path / "nonexist").exists()


def test_out_and_csv_naming_one_file_are_refused(run, tmp_path):
    with pytest.raises(ValueError, match="--out and --csv are both"):
        main([str(run), "--out", str(tmp_path / "t"), "--csv", str(tmp_path / "." / "t")])


def test_an_output_file_that_is_a_summary_read_is_refused(run, tmp_path):
    before = (run / "summary.json").read_text()
    with pytest.raises(ValueError, match=r"--csv .*summary.json: is a summary this report reads"):
        main([str(tmp_path / "ev"), "--csv", str(run / "summary.json")])
    assert (run / "summary.json").read_text() == before


def test_one_folder_given_twice_is_refused_naming_both_arguments(run, tmp_path):
    _write(tmp_path / "ev" / "other", _summary(label="other"))
    # the same folder twice, and a folder and its parent (which finds it again): both would print a row twice
    same = str(run)
    with pytest.raises(ValueError, match=rf"{run / 'summary.json'}: given twice, by {run} and by {run};"):
        report.collect_rows([same, same])  # one object twice: told apart by position, not identity
    with pytest.raises(ValueError, match=rf"given twice, by {run} and by {run}/"):
        report.collect_rows([run, f"{run}/"])
    with pytest.raises(ValueError, match=rf"given twice, by {tmp_path / 'ev'} and by {run}"):
        report.collect_rows([tmp_path / "ev", run])


def test_the_cli_prints_a_refusal_as_one_line(run, tmp_path):
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(report.__file__).rsplit("/endo3r/", 1)[0]}
    argv = [sys.executable, "-m", "endo3r.evaluation.report", str(run), "--out", str(tmp_path)]
    done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    expected = f"python -m endo3r.evaluation.report: error: --out {tmp_path}: is a folder"  # as argparse names it
    assert done.stderr.startswith(expected), done.stderr


def test_an_unwritable_table_is_one_line_naming_it_exit_1(run, tmp_path, monkeypatch, capsys):
    """The OS names only the temporary (`.tmp-...-table.md`); the report says which table, where and what to do, and
    ends as every command does (`endo3r.cli.run_guarded`: an output write's EACCES is 1, not a traceback or 2)."""
    import errno

    from endo3r.cli import run_guarded

    def refuse(src, dst):
        raise PermissionError(errno.EACCES, "Permission denied", str(src))

    monkeypatch.setattr(os, "replace", refuse)
    md = tmp_path / "table.md"
    assert run_guarded(lambda: main([str(run), "--out", str(md)]), "endo3r.evaluation.report") == 1
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"endo3r.evaluation.report: error: {tmp_path}: writing --out table.md failed")
    assert "pass another --out" in line
