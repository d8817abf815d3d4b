"""A raw file that changes while its unit runs (a sync or copy into the raw folder during a prepare): the unit is
failed, not recorded, so no key holds outputs of other bytes than it was planned with; the rerun plans the new
bytes under a new key and takes the other units from the old one."""

from __future__ import annotations

import dataclasses
import os

import engine_toy
from test_engine_run import Toy


def test_a_unit_whose_raw_file_changes_while_it_runs_is_failed_not_recorded(tmp_path, monkeypatch):
    toy = Toy(tmp_path)
    real = engine_toy.STAGES["count"]
    edits = {"u2"}

    def run(ctx):
        out = real.run_unit(ctx)
        if ctx.unit in edits:  # the rsync lands while the unit runs: new content, new mtime
            f = toy.raw / ctx.unit / "f0.txt"
            f.write_text("99")
            os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
            edits.discard(ctx.unit)
        return out

    monkeypatch.setitem(engine_toy.STAGES, "count", dataclasses.replace(real, run_unit=run))
    res = toy.run()
    count = res.get("alpha", "count")
    assert count.state == "failed" and list(count.failed) == ["u2"] and count.done == 3
    assert "unit u2: its raw files changed while it ran" in count.failed["u2"]
    assert toy.called("count") == ["u0", "u1", "u2", "u3"]
    toy.reset_calls()
    res = toy.run()  # planned again: u2 has a new digest, the others are taken from the old key
    assert res.ok and toy.called("count") == ["u2"]
    assert (toy.final("count") / "u2" / "value.txt").read_text() == "a 120\n"  # 99 + 21: the new bytes
