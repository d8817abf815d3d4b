"""A full disk (ENOSPC, a quota) while units run: the stage stops at the first such unit instead of failing every
other one after its work, the summary says to free space (not to leave the units out), a failure report that cannot
be written is only logged, and the resume after freeing space finishes."""

from __future__ import annotations

import dataclasses
import errno

import engine_toy
import pytest
from test_engine_run import Toy

from pipeline import units
from pipeline.runner import summary


def _full_disk_from(unit: str, monkeypatch):
    """Make `count` raise ENOSPC from `unit` on (as h5py does: its own error raised from the OSError), and writing
    failure reports fail too, as they would on that disk."""
    real = engine_toy.STAGES["count"]
    full = {"on": True}

    def run(ctx):
        if full["on"] and ctx.unit >= unit:
            try:
                raise OSError(errno.ENOSPC, "No space left on device")
            except OSError as e:
                raise RuntimeError("Can't write data (file write failed)") from e
        return real.run_unit(ctx)

    monkeypatch.setitem(engine_toy.STAGES, "count", dataclasses.replace(real, run_unit=run))
    real_write = units.write_json_atomic

    def write(path, data):
        if full["on"] and path.parent.name == units.FAILED_DIR:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_write(path, data)

    monkeypatch.setattr(units, "write_json_atomic", write)
    return full


def test_a_full_disk_stops_the_stage_and_the_summary_says_to_free_space(tmp_path, monkeypatch, caplog):
    toy = Toy(tmp_path)
    full = _full_disk_from("u1", monkeypatch)
    res = toy.run()
    count = res.get("alpha", "count")
    assert count.state == "failed" and count.disk_full and count.done == 1
    assert list(count.failed) == ["u1"]  # u2, u3 were not run: they would have failed alike
    assert "RuntimeError: Can't write data" in count.failed["u1"]
    assert "its failure report" in caplog.text and "could not be written" in caplog.text
    lines = summary(res, "prepare")
    assert any(line.startswith("FAILED count[alpha]: 1/4 units done (the disk of ") for line in lines)
    assert any("free space under" in line and "then resume" in line for line in lines)
    assert not any("exclude" in line for line in lines)  # leaving units out cannot help
    full["on"] = False
    assert toy.run().ok


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT, errno.EFBIG])
def test_full_disk_errno_follows_the_exception_chain(code):
    try:
        try:
            raise OSError(code, "full")
        except OSError as e:
            raise ValueError("wrapped") from e
    except ValueError as outer:
        assert units.full_disk_errno(outer) == code
    assert units.full_disk_errno(OSError(errno.EACCES, "denied")) is None and units.full_disk_errno(None) is None


def test_a_wrapped_file_size_limit_error_says_to_raise_the_limit(tmp_path, monkeypatch):
    # h5py re-raises EFBIG as its own error: the advice comes from the chain, not from the message text
    toy = Toy(tmp_path)
    real = engine_toy.STAGES["count"]

    def run(ctx):
        try:
            raise OSError(errno.EFBIG, "File too large")
        except OSError as e:
            raise RuntimeError("Can't write data") from e

    monkeypatch.setitem(engine_toy.STAGES, "count", dataclasses.replace(real, run_unit=run))
    res = toy.run()
    count = res.get("alpha", "count")
    assert count.disk_errno == errno.EFBIG and "file-size limit" in count.message
    assert any("raise `ulimit -f`" in line for line in summary(res, "prepare"))


def test_with_workers_a_full_disk_cancels_the_queued_units(tmp_path):
    # every queued unit would fail alike after its own work: the pool drops those not started yet
    toy = Toy(tmp_path, n_units=10)
    res = toy.run("stages.count.runtime.disk_full_units=[u1]", "stages.count.runtime.sleep=0.3", workers=2)
    count = res.get("alpha", "count")
    assert count.state == "failed" and count.disk_full and list(count.failed) == ["u1"]
    assert len(toy.called("count")) < 10  # the ones still queued when u1 failed never ran
    assert toy.run(workers=2).ok  # the disk "freed": the resume runs only what is left
