"""A finished stage whose manifest.json cannot be read (truncated by a full disk, overwritten): `status` shows it
partial with the command that reopens it, a stage reading it that is cached stays cached, and reopening keeps every
unit whose own record and files are intact (nothing reruns). Before, status and prepare both raised."""

from __future__ import annotations

import json
import shlex

from test_engine_run import Toy

from pipeline.runner import summary
from pipeline.status import collect_status, damage_notes
from pipeline.store import MANIFEST_NAME


def test_an_unreadable_manifest_is_reopened_keeping_its_intact_units(tmp_path):
    toy = Toy(tmp_path)
    assert toy.run().ok
    manifest = toy.final("count") / MANIFEST_NAME
    manifest.write_text(manifest.read_text()[:40])  # cut short mid-write
    toy.reset_calls()

    rows = collect_status(toy.cfg())
    assert [(r.stage, r.cell) for r in rows] == [
        ("count", "partial 4/4 (damaged: manifest.json)"),
        ("double", "cached"),
    ]
    (note,) = damage_notes(rows, ["prepare"])
    assert note.startswith("count[alpha]: its finished folder's manifest.json cannot be read (")
    assert note.endswith(
        "to reopen it (the 4 unit(s) whose own records are intact are kept): prepare --datasets alpha --only count"
    )

    # the stage reading it is cached at its key: it reads none of it, so it is not held up
    res = toy.run(only=["double"])
    assert res.ok and res.get("alpha", "double").state == "cached"

    (toy.final("count") / "u2" / "value.txt").unlink()  # and one unit's file lost with it: only that one reruns
    res = toy.run(only=["count"])
    assert res.ok and res.get("alpha", "count").state == "done", summary(res, "prepare")
    assert toy.called("count") == ["u2"]
    assert {r.stage: r.cell for r in collect_status(toy.cfg())} == {"count": "cached", "double": "cached"}
    assert (toy.final("count") / "u2" / "value.txt").read_text() == "a 41\n"  # tag a, 20 + 21


def test_a_finished_folder_without_its_manifest_is_reopened_not_stuck(tmp_path):
    # an interrupted cp -r / rsync of a cache: the folder is there, its manifest not; promotion then failed forever
    # ("Directory not empty") and status called the stage missing
    toy = Toy(tmp_path)
    assert toy.run().ok
    (toy.final("count") / MANIFEST_NAME).unlink()
    toy.reset_calls()
    rows = collect_status(toy.cfg())
    cells = [(r.stage, r.cell) for r in rows]
    assert cells == [("count", "partial 4/4 (damaged: manifest.json)"), ("double", "cached")]
    assert damage_notes(rows, ["prepare"])[0].startswith("count[alpha]: its finished folder's manifest.json is missing")
    res = toy.run()
    assert res.ok and res.get("alpha", "count").state == "done" and toy.called("count") == []
    assert {r.stage: r.cell for r in collect_status(toy.cfg())} == {"count": "cached", "double": "cached"}


def test_a_manifest_of_another_key_or_of_no_stage_is_damage_not_a_stuck_folder(tmp_path):
    # another key's manifest (a folder copied under this name) made every prepare fail on "Directory not empty";
    # a JSON list crashed status and prepare with an AttributeError
    toy = Toy(tmp_path)
    assert toy.run().ok
    manifest = toy.final("count") / MANIFEST_NAME
    good = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**good, "key": "0" * 64}))
    (cell,) = [r.cell for r in collect_status(toy.cfg()) if r.stage == "count"]
    assert cell == "partial 0/4 (damaged: manifest.json)"  # its unit records may be the other key's: none kept
    toy.reset_calls()
    assert toy.run().ok and toy.called("count") == ["u0", "u1", "u2", "u3"]
    for shape in ([1, 2], "text", {"key": good["key"]}):
        manifest = toy.final("count") / MANIFEST_NAME
        manifest.write_text(json.dumps(shape))
        toy.reset_calls()
        assert toy.run().ok and toy.called("count") == [], shape  # unreadable: intact units kept


def test_status_verify_finds_a_same_size_corruption_that_sizes_miss(tmp_path, capsys):
    # a flipped byte keeps the size: only a rehash sees it (prepare --verify repairs it; status --verify shows it)
    from pipeline.cli import main

    toy = Toy(tmp_path)
    assert toy.run().ok
    out = toy.final("count") / "u2" / "value.txt"
    out.write_text(out.read_text().replace("41", "14"))
    cli = ["status", "--configs-dir", str(toy.cfg_dir)]
    assert main(cli) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("alpha")]
    assert row.split()[1] == "cached"
    assert main([*cli, "--verify"]) == 0
    text = capsys.readouterr().out
    assert "partial 3/4 (damaged: u2)" in text and "1 of 4 finished unit(s) damaged (first: unit u2" in text
    # the repair it prints rehashes too: a plain prepare checks sizes only and calls the stage up to date
    (note,) = [line for line in text.splitlines() if "to redo only those:" in line]
    repair = shlex.split(note.split("to redo only those: ", 1)[1])
    assert "--verify" in repair
    assert main(repair[repair.index("prepare") :]) == 0
    capsys.readouterr()
    assert main([*cli, "--verify"]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("alpha")]
    assert row.split()[1] == "cached" and out.read_text() == "a 41\n"  # u2 redone
