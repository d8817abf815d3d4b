"""`status` over damaged finished stages of the synthetic mix (tiny): a truncated and a deleted output file, and a
unit missing from a manifest, are called damaged exactly as `prepare` finds them, with a note naming the first
damaged unit and the command that redoes only those; status itself writes nothing and takes no lock."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
from pathlib import Path

import pytest
from _prepare_overrides import synthetic_overrides

from pipeline.cli import main
from pipeline.config import compose
from pipeline.keys import FileHashCache
from pipeline.plan import load_final, plan_dataset
from pipeline.runner import RunOptions, prepare

REPO = Path(__file__).resolve().parents[2]
FRAMES, W, H = 3, 64, 48


@pytest.fixture(scope="module")
def prepared(tmp_path_factory) -> tuple[Path, Path]:
    """(raw root, cache root) of the synthetic mix prepared once at its tiny size; tests work on copies."""
    base = tmp_path_factory.mktemp("status_damaged")
    raw, cache = base / "raw", base / "cache"
    res = prepare(compose(REPO / "configs", _overrides(raw, cache)), RunOptions())
    assert res.ok, [(o.stage, o.state, o.message) for o in res.outcomes]
    return raw, cache


def _overrides(raw: Path, cache: Path) -> list[str]:
    return synthetic_overrides(raw, cache, FRAMES, W, H, "progress=false")


def _copy(prepared, tmp_path: Path) -> tuple[list[str], dict]:
    """(overrides of a private copy of the prepared cache, stage -> its plan there)."""
    raw, cache = prepared
    mine = tmp_path / "cache"
    shutil.copytree(cache, mine)
    overrides = _overrides(raw, mine)
    cfg = compose(REPO / "configs", overrides)
    dplan = plan_dataset(cfg, cfg.datasets["synthetic"], FileHashCache(mine / "h.json", readonly=True))
    return overrides, dplan.stages


def _snapshot(root: Path) -> dict[str, tuple]:
    """Every entry under root with its type, size and mtime: what a read-only command must leave as it was."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            out[p.relative_to(root).as_posix()] = (p.is_dir(), st.st_size, st.st_mtime_ns)
    return out


def _status(overrides: list[str], capsys) -> list[str]:
    capsys.readouterr()
    assert main(["status", *overrides]) == 0
    return capsys.readouterr().out.splitlines()


def _cells(lines: list[str]) -> dict[str, str]:
    """stage -> cell of the synthetic row (cells are separated by two or more blanks)."""
    header, row = lines[0], next(line for line in lines if line.startswith("synthetic "))
    stages = header.split()[1:]
    return dict(zip(stages, re.split(r"\s{2,}", row)[1:], strict=True))


def _notes(lines: list[str], stage: str) -> list[str]:
    return [line for line in lines if line.startswith(f"note: {stage}[synthetic]: ")]


def test_truncated_and_deleted_outputs_show_damaged_with_the_redo_command(prepared, tmp_path, capsys):
    overrides, plans = _copy(prepared, tmp_path)
    flow = plans["optical_flow"].dirs.final / "sequence_0000" / "optical_flow.h5"
    full = flow.stat().st_size
    flow.write_bytes(flow.read_bytes()[:100])  # truncated
    (plans["rectify"].dirs.final / "sequence_0001" / "rectify.h5").unlink()  # deleted
    cache = tmp_path / "cache"
    before = _snapshot(cache)

    lines = _status(overrides, capsys)
    assert _snapshot(cache) == before  # read-only: no file, folder or lock file written, nothing touched
    cells = _cells(lines)
    assert cells["rectify"] == "partial 1/2 (damaged: sequence_0001)"
    assert cells["optical_flow"] == "partial 1/2 (damaged: sequence_0000)"
    assert cells["stereo_depth"] == "cached" and cells["pack"] == "cached"

    (flow_note,) = _notes(lines, "optical_flow")
    assert "1 of 2 finished unit(s) damaged (first: unit sequence_0000: " in flow_note
    assert f"optical_flow.h5 has 100 bytes, the record says {full})" in flow_note
    (rect_note,) = _notes(lines, "rectify")
    assert "(first: unit sequence_0001: rectify.h5 is missing)" in rect_note
    assert _notes(lines, "stereo_depth") == []

    # the note's command is a real one: it redoes the damaged unit only, and status is clean afterwards
    cmd = shlex.split(rect_note.split("to redo only those: ", 1)[1])
    assert cmd[1:3] == ["-m", "pipeline"] and cmd[-4:] == ["--datasets", "synthetic", "--only", "rectify"]
    intact = plans["rectify"].dirs.final / "sequence_0000" / "rectify.h5"
    inode = intact.stat().st_ino
    assert main(cmd[3:]) == 0
    assert intact.stat().st_ino == inode  # the intact unit was kept, not rewritten
    assert (plans["rectify"].dirs.final / "sequence_0001" / "rectify.h5").is_file()
    cells = _cells(_status(overrides, capsys))
    assert cells["rectify"] == "cached" and cells["optical_flow"] == "partial 1/2 (damaged: sequence_0000)"


def test_a_unit_missing_from_the_manifest_is_damaged_as_prepare_finds_it(prepared, tmp_path, capsys):
    overrides, plans = _copy(prepared, tmp_path)
    plan = plans["video_depth"]
    path = plan.dirs.final / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["units"] = [u for u in manifest["units"] if u["id"] != "sequence_0001"]
    path.write_text(json.dumps(manifest))
    assert set(load_final(plan)) == {"sequence_0000"}

    lines = _status(overrides, capsys)
    assert _cells(lines)["video_depth"] == "partial 1/2 (damaged: sequence_0001)"
    (note,) = _notes(lines, "video_depth")
    assert "(first: unit sequence_0001: no record in the manifest)" in note
    # prepare's dry run finds the same damage: status and prepare agree
    res = prepare(compose(REPO / "configs", overrides), RunOptions(dry_run=True))
    o = res.get("synthetic", "video_depth")
    assert o.state == "would run" and o.done == 1
