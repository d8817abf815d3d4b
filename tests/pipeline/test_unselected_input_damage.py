"""`--only B --force` over a damaged finished input A that is not selected: B is neither deleted nor run, the
message names A's unit, file and sizes, and the resume line selects A too (which redoes only the damaged unit)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from test_engine_run import Toy

from endo3r.backends.h5io import FramesH5
from pipeline.runner import SKIPPED, with_only_added


def _truncate(path, keep: int) -> tuple[int, int]:
    data = path.read_bytes()
    path.write_bytes(data[:keep])
    return len(data), keep


def test_forced_stage_over_a_damaged_unselected_input_is_kept_and_resumed(tmp_path):
    toy = Toy(tmp_path)
    assert toy.run().ok
    double = toy.final("double")
    before = {p: p.read_bytes() for p in double.rglob("*") if p.is_file()}
    full, short = _truncate(toy.final("count") / "u2" / "value.txt", 1)
    toy.reset_calls()
    res = toy.run(only=["double"], force=True, resume_cmd="python -m pipeline prepare x=1 --only double")
    o = res.get("alpha", "double")
    assert not res.ok and o.state == SKIPPED and o.inputs_to_redo == ["count"] and o.force_kept
    assert f"input count[alpha] is damaged in {toy.final('count')}" in o.message
    assert f"unit u2: value.txt has {short} bytes, the record says {full}" in o.message
    assert toy.called("double") == [] and {p: p.read_bytes() for p in double.rglob("*") if p.is_file()} == before
    lines = "\n".join(toy_summary(res))
    assert "python -m pipeline prepare x=1 --only count,double" in lines
    assert "rerun this command with the same --force/--from" in lines
    # the resume line: count redoes its damaged unit only; double, intact, stays cached
    res = toy.run(only=["count", "double"])
    assert res.ok and toy.called("count") == ["u2"] and toy.called("double") == []
    assert (toy.final("count") / "u2" / "value.txt").stat().st_size == full


def test_plain_only_over_a_damaged_input_does_not_run_it(tmp_path):
    toy = Toy(tmp_path)
    assert toy.run(only=["count"]).ok
    _truncate(toy.final("count") / "u0" / "value.txt", 0)
    res = toy.run(only=["double"])
    o = res.get("alpha", "double")
    assert o.state == SKIPPED and not o.force_kept and "nothing of it ran" in o.message
    assert toy.called("double") == []


def toy_summary(res):
    from pipeline.runner import summary

    return summary(res, "python -m pipeline prepare x=1 --only double")


def test_with_only_added():
    assert with_only_added("p --only pack --workers 2", ["rectify"]) == "p --only rectify,pack --workers 2"
    assert with_only_added("p --only=pack", ["rectify", "pack"]) == "p --only=rectify,pack"
    assert with_only_added("p a=1", ["rectify"]) == "p a=1"  # no --only: every stage runs already
    assert with_only_added("p 'x=a b' --only pack", ["r"]) == "p 'x=a b' --only r,pack"


def test_framesh5_open_error_names_the_file(tmp_path):
    path = tmp_path / "s.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("x", data=np.arange(1000.0))
    _truncate(path, path.stat().st_size // 2)
    with pytest.raises(OSError, match=f"cannot open '{path}' as HDF5: .*truncated"):
        FramesH5(path).read("x")


def test_a_cached_stage_over_a_damaged_unselected_input_stays_cached(tmp_path):
    toy = Toy(tmp_path)
    assert toy.run().ok
    (toy.final("count") / "u2" / "value.txt").unlink()  # e.g. a user freeing disk from an intermediate stage
    toy.reset_calls()
    res = toy.run(only=["double"])
    o = res.get("alpha", "double")
    assert res.ok and o.state == "cached" and toy.called("double") == [] and toy.called("count") == []
