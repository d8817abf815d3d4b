"""check-data's `next:` command carries every argument prepare needs to read what was checked: a configs folder
other than the default one (`--configs-dir D`, `--configs-dir=D`, `configs_dir=D`) with the dataset, root, prepare
overrides and run flags; followed as printed, it plans from that folder."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from endo3r import paths
from endo3r.cli import main as endo3r_main
from endo3r.data.check import main
from tests._hints import REPO, prepare_words

SPELLINGS = {
    "flag": lambda d: ["--configs-dir", str(d)],
    "flag=": lambda d: [f"--configs-dir={d}"],
    "key": lambda d: [f"configs_dir={d}"],
}


@pytest.fixture
def configs_copy(tmp_path, monkeypatch) -> Path:
    """A copy of the repository's configs with a mix (`mine`) only the copy has, as `endo3r configs --copy` makes."""
    monkeypatch.delenv(paths.ENV_VAR, raising=False)
    copy = tmp_path / "cfgcopy"
    shutil.copytree(REPO / "configs", copy)
    shutil.copy(copy / "mixes" / "synthetic.yaml", copy / "mixes" / "mine.yaml")
    return copy


def _next_words(capsys) -> tuple[str, list[str]]:
    (line,) = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("next: ")]
    return prepare_words(line.removeprefix("next: "))


@pytest.mark.parametrize("spelling", SPELLINGS)
def test_the_next_command_reads_the_configs_folder_checked(spelling, configs_copy, tmp_path, capsys):
    gen = tmp_path / "gen"  # a generated root not rendered yet: a note, not a failure
    cache = f"cache_root={tmp_path / 'cache'}"
    argv = ["mix=mine", *SPELLINGS[spelling](configs_copy), "dataset=synthetic", f"root={gen}", "frames=all"]
    assert main([*argv, cache, "--workers", "2"]) == 0
    mix, args = _next_words(capsys)
    # frames= is the check's alone; everything else is prepare's, in the order the check composed it
    root = f"datasets.synthetic.source.root={gen}"
    assert (mix, args) == (
        "mine",
        ["--configs-dir", str(configs_copy), "--datasets", "synthetic", root, cache, "--workers", "2"],
    )
    if spelling != "flag":
        return
    # followed as printed, prepare plans from the copy; without the folder it reads the default configs (no `mine`)
    assert endo3r_main(["prepare", f"mix={mix}", *args, "--dry-run"]) == 0
    assert "dry run: nothing was written" in capsys.readouterr().out
    assert endo3r_main(["prepare", f"mix={mix}", *args[2:], "--dry-run"]) == 2
    assert "mine" in capsys.readouterr().err


def test_the_default_configs_folder_named_is_not_repeated(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(paths.ENV_VAR, raising=False)
    gen = tmp_path / "gen"
    assert main(["mix=synthetic", f"configs_dir={paths.configs_dir()}", f"datasets.synthetic.source.root={gen}"]) == 0
    assert _next_words(capsys) == ("synthetic", [f"datasets.synthetic.source.root={gen}"])
