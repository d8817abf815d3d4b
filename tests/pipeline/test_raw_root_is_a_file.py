"""A real dataset's raw root that is a file is named as one: before, prepare said "raw folder .../mk.py does not
exist" (the user looks for a missing folder) and status called it "missing (no raw data)"."""

from __future__ import annotations

from endo3r.paths import configs_dir
from pipeline.cli import main


def _args(tmp_path, root) -> list[str]:
    cache = f"cache_root={tmp_path / 'cache'}"
    return [
        "--configs-dir",
        str(configs_dir()),
        "mix=hybrid",
        "--datasets",
        "scared",
        cache,
        f"datasets.scared.source.root={root}",
    ]


def test_prepare_and_status_say_the_root_is_a_file(tmp_path, capsys):
    a_file = tmp_path / "mk.py"
    a_file.write_text("x = 1\n")
    assert main(["prepare", *_args(tmp_path, a_file), "--dry-run"]) == 1
    expected = f"dataset 'scared': source.root {a_file} is a file, expected a folder (check ENDO3R_RAW or "
    out = capsys.readouterr().out
    assert expected in out and "does not exist" not in out
    assert main(["status", *_args(tmp_path, a_file)]) == 0
    out = capsys.readouterr().out
    assert expected in out and "no raw data" not in out


def test_a_missing_root_still_says_it_does_not_exist(tmp_path, capsys):
    gone = tmp_path / "gone"
    assert main(["prepare", *_args(tmp_path, gone), "--dry-run"]) == 1
    assert f"dataset 'scared': raw folder {gone} does not exist (set ENDO3R_RAW" in capsys.readouterr().out
