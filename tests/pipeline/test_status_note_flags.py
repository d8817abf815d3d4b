"""The command a `status` footnote prints ("see that state") shows what the note says is cached there: it keeps the
flags that decided the note (`--verify`, `--datasets`), composes from the configs folder the recorded prepare
composed from, and says why it lacks the table's `--strict-code` when that prepare keyed no code."""

from __future__ import annotations

import shlex
import shutil

from test_engine_run import Toy
from test_engine_strict import toy  # noqa: F401 - toy is a fixture
from test_status_history import _cells, _prepare, _status

from pipeline.cli import main
from pipeline.store import MANIFEST_NAME


def _see(out: str) -> tuple[str, list[str]]:
    """The `see that state` line of note [1], and its command's arguments after `status`."""
    line = next(ln for ln in out.splitlines() if "see that state" in ln)
    words = shlex.split(line.split(": ", 1)[1].split("   (or")[0])
    return line, words[words.index("status") + 1 :]


def test_a_plain_prepare_seen_from_a_strict_table_says_why_its_command_has_no_strict_code(toy, capsys):  # noqa: F811
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir)]) == 0
    out = _status(toy, capsys, "--strict-code")
    assert _cells(out)["count"] == "stale (strict_code turned on (code now keyed)) [1]"
    line, args = _see(out)
    assert "that prepare keyed no code: without --strict-code" in line, line
    assert args == ["--configs-dir", str(toy.cfg_dir), "mix=toy"]
    # the command as printed shows the note's state; the table's --strict-code added back would not
    assert set(_cells(_status(toy, capsys, *args[2:])).values()) == {"cached"}
    assert _cells(_status(toy, capsys, *args[2:], "--strict-code"))["count"].startswith("stale")


def test_a_strict_prepare_seen_from_a_plain_table_keeps_strict_code(toy, capsys):  # noqa: F811
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir), "--strict-code"]) == 0
    out = _status(toy, capsys)
    line, args = _see(out)
    assert "that prepare keyed code: strict_code on" in line, line
    assert args == ["--configs-dir", str(toy.cfg_dir), "mix=toy", "strict_code=true"]
    assert set(_cells(_status(toy, capsys, *args[2:])).values()) == {"cached"}
    assert "keyed" not in _status(toy, capsys, "--strict-code", "stages.count.params.scale=2")  # same keying


def test_the_command_composes_from_the_recorded_prepares_configs_folder(tmp_path, capsys):
    t = Toy(tmp_path)
    _prepare(t)
    other = shutil.copytree(t.cfg_dir, tmp_path / "other_configs")  # same cache root, another scale
    (other / "stages" / "count.yaml").write_text("params:\n  scale: 2\nruntime:\n  batch_size: 1\n")
    capsys.readouterr()
    assert main(["status", "--configs-dir", str(other), "--datasets", "alpha"]) == 0
    out = capsys.readouterr().out
    assert _cells(out)["count"] == "stale (scale: 1 -> 2) [1]"
    _, args = _see(out)
    # the keys the note found cached were composed from t.cfg_dir: --configs-dir other would show them stale
    assert args == ["--configs-dir", str(t.cfg_dir), "--datasets", "alpha", "mix=toy"]
    assert main(["status", *args]) == 0
    assert set(_cells(capsys.readouterr().out).values()) == {"cached"}


def test_verify_is_kept_and_a_folder_only_a_rehash_finds_damaged_gets_no_note(tmp_path, capsys):
    t = Toy(tmp_path, stages=("count",))
    _prepare(t, "stages.count.params.scale=2")
    out = _status(t, capsys, "--verify")
    _, args = _see(out)
    assert args == ["--configs-dir", str(t.cfg_dir), "--verify", "mix=toy", "stages.count.params.scale=2"]
    # same size, other bytes: only a rehash sees it, and the rehashing status then calls that folder damaged
    (folder,) = [p.parent for p in (t.cache / "alpha" / "count").glob(f"*/{MANIFEST_NAME}")]
    victim = next(p for p in sorted((folder / "u0").rglob("*")) if p.is_file() and p.stat().st_size)
    victim.write_bytes(bytes(b ^ 0xFF for b in victim.read_bytes()))
    assert _cells(_status(t, capsys, *args[2:]))["count"].startswith("partial")
    assert _cells(_status(t, capsys, "--verify"))["count"] == "stale (scale: 2 -> 1)"  # no [1]: not cached there
    assert _cells(_status(t, capsys))["count"] == "stale (scale: 2 -> 1) [1]"  # sizes only: it is
