"""`prepare --dry-run` says, for each stage it would run, why: the same text `status` shows in that stage's cell,
and it writes nothing."""

from __future__ import annotations

import re
from pathlib import Path

from test_engine_run import Toy

from pipeline.cli import main


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder under `root`: relative path -> (size, mtime_ns)."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")}


def _reasons(out: str) -> dict[str, str]:
    """`stage[dataset]` -> reason, from the block a dry run prints."""
    head, _, rest = out.partition("would run, and why (as status says it):\n")
    assert rest, f"no reasons block in:\n{out}"
    found = {}
    for line in rest.splitlines():
        m = re.fullmatch(r"  (\w+\[\w+\]): (.*)", line)
        if m is None:
            break
        found[m.group(1)] = m.group(2)
    return found


def _status_cells(toy: Toy, capsys, *overrides: str) -> str:
    capsys.readouterr()
    assert main(["status", "--configs-dir", str(toy.cfg_dir), *overrides]) == 0
    return capsys.readouterr().out


def test_a_changed_param_is_named_and_nothing_is_written(tmp_path, capsys):
    toy = Toy(tmp_path)
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir)]) == 0
    before = _tree(tmp_path)
    capsys.readouterr()
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir), "--dry-run", "stages.count.params.scale=2"]) == 0
    out = capsys.readouterr().out
    assert _tree(tmp_path) == before  # no folder, no history line, no hash cache
    reasons = _reasons(out)
    # the plain prepare (history line 1) made the folders the reasons compare with; status footnotes that too
    against = " (compared with the cached output of the prepare recorded at history line 1)"
    assert reasons == {
        "count[alpha]": "stale (scale: 1 -> 2)" + against,
        "double[alpha]": "stale (input count changed)" + against,
    }
    assert out.rstrip().endswith("dry run: nothing was written")
    status = _status_cells(toy, capsys, "stages.count.params.scale=2")
    assert "stale (scale: 1 -> 2) [1]" in status and "stale (input count changed) [1]" in status
    assert "[1] cached under the overrides of the prepare recorded" in status and "(history line 1)" in status


def test_missing_partial_and_forced_stages_each_get_their_reason(tmp_path, capsys):
    toy = Toy(tmp_path)
    cfg = ["--configs-dir", str(toy.cfg_dir)]
    capsys.readouterr()
    assert main(["prepare", *cfg, "--dry-run"]) == 0
    assert _reasons(capsys.readouterr().out) == {"count[alpha]": "missing", "double[alpha]": "missing"}
    assert not toy.cache.exists()

    assert main(["prepare", *cfg, "stages.count.runtime.fail_units=[u1]"]) == 1  # count stops at 3 of 4 units
    capsys.readouterr()
    assert main(["prepare", *cfg, "--dry-run"]) == 0
    got = _reasons(capsys.readouterr().out)
    assert got == {"count[alpha]": "partial 3/4 (failed: u1)", "double[alpha]": "missing"}
    assert "partial 3/4 (failed: u1)" in _status_cells(toy, capsys)

    assert main(["prepare", *cfg]) == 0
    capsys.readouterr()
    assert main(["prepare", *cfg, "--dry-run"]) == 0
    assert "would run, and why" not in capsys.readouterr().out  # all cached: nothing to explain
    assert main(["prepare", *cfg, "--dry-run", "--from", "double"]) == 0
    assert _reasons(capsys.readouterr().out) == {
        "double[alpha]": "cached; recomputed because --force / --from selects it"
    }
