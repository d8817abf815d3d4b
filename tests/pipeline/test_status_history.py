"""`status` knows the recorded `prepare` invocations: a stage cached under a recorded invocation's overrides gets a
footnote naming them (its state is not changed), `--last` shows that invocation's state, and a raw input changed
since the recorded run stays stale in both."""

from __future__ import annotations

import dataclasses
import shlex

import engine_toy
from test_engine_run import Toy

from pipeline.cli import main
from pipeline.history import history_path, read_history
from pipeline.status import collect_status, format_notes, format_table, mark_recorded


def _prepare(toy: Toy, *args: str) -> None:
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir), *args]) == 0


def _status(toy: Toy, capsys, *args: str, rc: int = 0) -> str:
    capsys.readouterr()
    assert main(["status", "--configs-dir", str(toy.cfg_dir), *args]) == rc
    captured = capsys.readouterr()
    return captured.out + captured.err


def _cells(out: str) -> dict[str, str]:
    """Stage -> cell of the table's `alpha` row (columns split on the two-space gaps the table pads with)."""
    lines = out.splitlines()
    i = next(n for n, ln in enumerate(lines) if ln.startswith("dataset "))
    header, dashes, row = lines[i], lines[i + 1], lines[i + 2]
    starts = [n for n, c in enumerate(dashes) if c == "-" and (n == 0 or dashes[n - 1] == " ")]
    cols = [header[a:b].strip() for a, b in zip(starts, [*starts[1:], None])]
    vals = [row[a:b].strip() for a, b in zip(starts, [*starts[1:], None])]
    assert vals[0] == "alpha"
    return dict(zip(cols[1:], vals[1:]))


def test_status_names_the_recorded_overrides_a_stale_stage_is_cached_under(tmp_path, capsys):
    toy = Toy(tmp_path)
    _prepare(toy, "stages.count.params.scale=2")
    out = _status(toy, capsys)
    # The plain composition is stale (its state is unchanged), and the footnote names the recorded overrides.
    assert _cells(out) == {"count": "stale (scale: 2 -> 1) [1]", "double": "stale (input count changed) [1]"}
    (inv,) = read_history(toy.cache)
    note = next(ln for ln in out.splitlines() if ln.startswith("[1] "))
    assert note == (
        f"[1] cached under the overrides of the prepare recorded {inv.time} (history line 1): "
        "stages.count.params.scale=2"
    )
    hint = next(ln for ln in out.splitlines() if "see that state:" in ln)
    assert hint.endswith("(or: --last)")
    # The hinted command is copyable: run it (minus the interpreter) and the stages read cached.
    words = shlex.split(hint.split("see that state:", 1)[1].split("   (or")[0])
    args = words[words.index("status") + 1 :]
    assert args == ["--configs-dir", str(toy.cfg_dir), "mix=toy", "stages.count.params.scale=2"]
    again = _status(toy, capsys, *args[2:])
    assert _cells(again) == {"count": "cached", "double": "cached"} and "[1]" not in again

    out = _status(toy, capsys, "--datasets", "alpha")  # the hint keeps the flags that shape the table
    assert f"status --configs-dir {toy.cfg_dir} --datasets alpha mix=toy stages.count.params.scale=2" in out

    # Once the plain composition is prepared too, nothing needs a footnote.
    _prepare(toy)
    out = _status(toy, capsys)
    assert _cells(out) == {"count": "cached", "double": "cached"} and "cached under" not in out


def test_last_shows_the_recorded_state_and_prints_its_overrides(tmp_path, capsys):
    toy = Toy(tmp_path)
    _prepare(toy, "stages.count.params.scale=2")
    _prepare(toy, "stages.double.params.factor=3")  # recorded last; its count key is the plain one
    out = _status(toy, capsys, "--last")
    lines = out.splitlines()
    assert lines[0].startswith("under the overrides of the last recorded prepare of mix toy (")
    assert lines[0].endswith("history line 2):") and lines[1] == "  stages.double.params.factor=3"
    assert _cells(out) == {"count": "cached", "double": "cached"} and "[1]" not in out
    assert _status(toy, capsys, "--last", "mix=toy") == out  # mix= is allowed; it picks whose history to read

    # The plain table: count is cached as it is; double is cached under the most recent invocation that has it.
    out = _status(toy, capsys)
    assert _cells(out) == {"count": "cached", "double": "stale (factor: 3 -> 2) [1]"}
    assert "(history line 2): stages.double.params.factor=3" in out and "history line 1" not in out


def test_the_most_recent_invocation_that_has_a_stage_cached_is_named(tmp_path, capsys):
    toy = Toy(tmp_path)
    _prepare(toy, "stages.count.params.scale=2")
    _prepare(toy, "stages.count.params.scale=3")
    out = _status(toy, capsys)
    assert _cells(out) == {"count": "stale (scale: 3 -> 1) [1]", "double": "stale (input count changed) [1]"}
    assert "(history line 2): stages.count.params.scale=3" in out and "line 1" not in out
    # Both invocations have what an uncached scale=4 lacks: the most recent one (also --last's) is named.
    out = _status(toy, capsys, "stages.count.params.scale=4")
    assert "(history line 2): stages.count.params.scale=3" in out and "(or: --last)" in out and "[2]" not in out
    out = _status(toy, capsys, "stages.count.params.scale=2")
    assert _cells(out) == {"count": "cached", "double": "cached"} and "cached under" not in out


def test_a_raw_input_changed_after_the_recorded_run_still_shows_stale(tmp_path, capsys):
    toy = Toy(tmp_path)
    _prepare(toy, "stages.count.params.scale=2")
    (toy.raw / "u0" / "f0.txt").write_text("12345")  # new size: a new raw fingerprint
    out = _status(toy, capsys)
    assert _cells(out) == {
        "count": "stale (scale: 2 -> 1; raw data changed)",
        "double": "stale (input count changed)",
    }
    assert "cached under" not in out and "[1]" not in out
    out = _status(toy, capsys, "--last")
    assert "  stages.count.params.scale=2" in out.splitlines()
    assert _cells(out) == {"count": "stale (raw data changed)", "double": "stale (input count changed)"}


def test_only_the_stages_cached_under_the_recorded_overrides_get_the_note(tmp_path, capsys):
    toy = Toy(tmp_path)
    _prepare(toy, "stages.double.params.factor=5")
    _prepare(toy, "--only", "count", "stages.double.params.factor=2")  # plain keys, but double never ran
    out = _status(toy, capsys)
    assert _cells(out) == {"count": "cached", "double": "stale (factor: 5 -> 2) [1]"}
    assert "(history line 1): stages.double.params.factor=5" in out


def test_the_api_marks_rows_and_formats_notes(tmp_path):
    toy = Toy(tmp_path)
    _prepare(toy, "stages.count.params.tag=b")
    cfg = toy.cfg()
    rows = collect_status(cfg)
    assert [r.cached_under for r in rows] == [None, None]
    assert mark_recorded(cfg, rows) == []
    assert [r.state for r in rows] == ["stale", "stale"]  # never turned into cached
    (inv,) = read_history(toy.cache)
    assert all(r.cached_under.invocation == inv and r.cached_under.latest for r in rows)
    assert rows[0].detail == 'tag: "b" -> "a"'
    notes = format_notes(rows, ["python", "-m", "pipeline", "status"])
    assert len(notes) == 2 and notes[1].split(": ", 1)[1].startswith(
        "python -m pipeline status mix=toy stages.count.params.tag=b"
    )
    assert format_table(rows).splitlines()[2].endswith("[1]")


def test_bad_or_empty_history_does_not_break_status_but_stops_last(tmp_path, capsys, monkeypatch):
    toy = Toy(tmp_path)
    out = _status(toy, capsys, "--last", rc=2)
    assert "no recorded prepare of mix 'toy'" in out and str(history_path(toy.cache)) in out
    _prepare(toy, "stages.count.params.tag=z")
    out = _status(toy, capsys, "--last", "stages.count.params.scale=2", rc=2)
    assert "status --last" in out and "stages.count.params.scale=2" in out

    # A recorded invocation that no longer composes is reported under the table and skipped.
    @dataclasses.dataclass
    class NoTag:
        scale: int = 1
        """Multiplier of the sum."""

    monkeypatch.setitem(engine_toy.STAGES, "count", dataclasses.replace(engine_toy.STAGES["count"], Params=NoTag))
    out = _status(toy, capsys)
    assert _cells(out) == {"count": 'stale (tag: "z" -> (unset))', "double": "stale (input count changed)"}
    assert "note: " in out and "line 1 (mix=toy stages.count.params.tag=z) no longer composes" in out
    assert "no longer composes" in _status(toy, capsys, "--last", rc=2)
    monkeypatch.undo()

    with open(history_path(toy.cache), "a") as f:
        f.write('{"mix": "toy", "overr\n')
    out = _status(toy, capsys)
    assert "note: recorded prepare invocations not compared" in out and "line 2 is not valid JSON" in out
    assert _cells(out)["count"].startswith("stale")
