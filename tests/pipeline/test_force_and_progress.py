"""`--force` / `--from` never delete a stage another prepare is computing units of; `progress=false` silences the
stages' own bars too, not only the engine's."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import engine_toy
from _prepare_overrides import synthetic_overrides
from test_engine_run import Toy

import pipeline.runner as runner
from pipeline.cli import main
from pipeline.config import compose
from pipeline.keys import FileHashCache
from pipeline.plan import load_final, plan_dataset
from pipeline.units import UnitLocks, execute_unit, release, try_claim

REPO = Path(__file__).resolve().parents[2]


def _plans(toy: Toy, dataset: str = "alpha"):
    """Stage name -> its plan, for one dataset of the toy mix."""
    cfg = toy.cfg()
    return plan_dataset(cfg, cfg.datasets[dataset], FileHashCache(toy.cache / "h.json", readonly=True)).stages


def _tree(root: Path) -> dict[str, str]:
    """relpath -> sha256 of every file under root (a folder that is not there: {})."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _add_dataset(toy: Toy, tmp_path: Path, name: str) -> None:
    """A second dataset (its own raw folder of 4 units) in the toy mix."""
    raw = engine_toy.write_raw(tmp_path / f"raw_{name}", n_units=4)
    (toy.cfg_dir / "datasets" / f"{name}.yaml").write_text(
        f"name: {name}\nsource: {{root: {raw}}}\nstages: [count, double]\n"
    )
    (toy.cfg_dir / "mixes" / "toy.yaml").write_text(
        f"datasets:\n  - {{name: alpha, weight: 1.0}}\n  - {{name: {name}, weight: 1.0}}\n"
    )


# ---------------------------------------------------------------- --force / --from and units held elsewhere
# flock locks belong to an open file description, so a claim the test takes on its own descriptor excludes the
# engine in this process exactly as another prepare's claim would.


def test_from_leaves_a_partial_folder_another_prepare_is_writing_into_alone(tmp_path, capsys):
    toy = Toy(tmp_path)
    count = _plans(toy)["count"]
    fd = try_claim(UnitLocks(count.dirs.lock).unit("u2"))
    assert fd is not None
    try:
        # The other prepare is inside u2 (a half-written file, no record); u0, u1, u3 are recorded.
        first = toy.run(only=["count"])
        assert first.get("alpha", "count").state == "pending" and first.get("alpha", "count").busy == ["u2"]
        (count.dirs.partial / "u2").mkdir()
        (count.dirs.partial / "u2" / "half.bin").write_bytes(b"half")
        before = _tree(count.dirs.partial)
        assert "units/u0.json" in before and "u2/half.bin" in before
        toy.reset_calls()

        res = toy.run(from_="count")
        c, d = res.get("alpha", "count"), res.get("alpha", "double")
        assert (c.state, c.refused, c.busy) == ("skipped", True, ["u2"])
        assert c.message == (
            "--force/--from not applied: another prepare holds 1 unit(s) of stage count of dataset alpha (u2); "
            "nothing of it was deleted; rerun when it has finished"
        )
        assert (d.state, d.refused) == ("skipped", True) and "input count of dataset alpha" in d.message
        assert not res.ok  # exit 1: the recompute that was asked for did not happen
        assert toy.called("count") == [] and toy.called("double") == []
        assert _tree(count.dirs.partial) == before  # the other prepare's work is untouched
        lines = runner.summary(res, "python -m pipeline prepare")
        assert f"SKIPPED count[alpha]: {c.message}" in lines
        assert lines[-1].startswith("2 forced stage(s) were left as they were")
        assert lines[-1].endswith("rerun this command with the same --force/--from")
        assert not any(line.startswith("to resume") for line in lines)  # its command drops --from

        assert main(["prepare", "--configs-dir", str(toy.cfg_dir), "--from", "count"]) == 1
        out = capsys.readouterr().out
        assert "another prepare holds 1 unit(s) of stage count of dataset alpha (u2)" in out
        assert _tree(count.dirs.partial) == before
    finally:
        release(fd)

    # Once the other prepare is gone the same command recomputes everything.
    toy.reset_calls()
    res = toy.run(from_="count")
    assert res.ok and [o.state for o in res.outcomes] == ["done", "done"]
    assert toy.called("count") == ["u0", "u1", "u2", "u3"] and toy.called("double") == ["u0", "u1", "u2", "u3"]
    assert not (count.dirs.final / "u2" / "half.bin").exists() and not count.dirs.partial.exists()


def test_force_refuses_only_the_held_stage_and_dataset(tmp_path):
    toy = Toy(tmp_path)
    _add_dataset(toy, tmp_path, "beta")
    assert toy.run().ok
    a_count, a_double = _plans(toy, "alpha")["count"], _plans(toy, "alpha")["double"]
    b_count = _plans(toy, "beta")["count"]
    for plan in (a_count, a_double, b_count):  # unrecorded files: they survive only a folder that is not rebuilt
        (plan.dirs.final / "marker.txt").write_text("old")
    kept = {p.dirs.final: _tree(p.dirs.final) for p in (a_count, a_double)}
    toy.reset_calls()

    fd = try_claim(UnitLocks(a_double.dirs.lock).unit("u1"))  # e.g. a prepare redoing a damaged unit of double
    try:
        res = toy.run(force=True)
    finally:
        release(fd)
    states = {(o.dataset, o.stage): (o.state, o.refused) for o in res.outcomes}
    assert states == {
        ("alpha", "count"): ("done", False),  # upstream of the held stage: recomputed as asked
        ("alpha", "double"): ("skipped", True),
        ("beta", "count"): ("done", False),
        ("beta", "double"): ("done", False),
    }
    assert not res.ok
    # alpha's count and both of beta's stages ran on every unit; alpha's double on none.
    assert toy.called("count") == sorted(["u0", "u1", "u2", "u3"] * 2)
    assert toy.called("double") == ["u0", "u1", "u2", "u3"]
    assert not (a_count.dirs.final / "marker.txt").exists() and not (b_count.dirs.final / "marker.txt").exists()
    assert _tree(a_double.dirs.final) == kept[a_double.dirs.final]
    assert res.get("alpha", "double").message.startswith(
        "--force/--from not applied: another prepare holds 1 unit(s) of stage double of dataset alpha (u1)"
    )


def test_a_forced_shard_checks_only_its_own_units(tmp_path):
    toy = Toy(tmp_path, stages=("count",))
    assert toy.run().ok
    count = _plans(toy)["count"]
    mine = runner.shard_units(["u0", "u1", "u2", "u3"], (0, 2))
    assert mine == ["u0", "u2"]
    toy.reset_calls()

    # Shard 1 of the same forced array is running u1: shard 0 goes on with its own units.
    fd = try_claim(UnitLocks(count.dirs.lock).unit("u1"))
    try:
        res = toy.run(force=True, shard=(0, 2))
        o = res.get("alpha", "count")
        assert (o.state, o.refused) == ("pending", False) and toy.called("count") == ["u0", "u2"]
    finally:
        release(fd)

    # A plain prepare holds u2, one of this shard's units: the shard deletes none of its records.
    fd = try_claim(UnitLocks(count.dirs.lock).unit("u2"))
    try:
        records = _tree(count.dirs.partial / "units")
        toy.reset_calls()
        res = toy.run(force=True, shard=(0, 2))
        o = res.get("alpha", "count")
        assert (o.state, o.refused, o.busy) == ("skipped", True, ["u2"]) and toy.called("count") == []
        assert _tree(count.dirs.partial / "units") == records
    finally:
        release(fd)


def test_dry_run_force_with_a_held_unit_deletes_nothing(tmp_path):
    toy = Toy(tmp_path)
    assert toy.run().ok
    count = _plans(toy)["count"]
    before = _tree(toy.cache / "alpha")
    fd = try_claim(UnitLocks(count.dirs.lock).unit("u0"))
    try:
        res = toy.run(force=True, dry_run=True)
    finally:
        release(fd)
    assert [o.state for o in res.outcomes] == ["would run", "would run"]
    assert _tree(toy.cache / "alpha") == before and load_final(count) is not None


# ---------------------------------------------------------------- progress=false reaches the stages


def test_a_unit_learns_the_progress_setting_from_its_context(tmp_path):
    seen = []

    def run(ctx):
        seen.append(ctx.progress)
        (ctx.out_dir / "x.txt").write_text("x")

    for flag in (False, True):
        task, partial = engine_toy.one_unit_task(tmp_path, run, progress=flag)
        partial.mkdir(parents=True, exist_ok=True)
        assert execute_unit(task).error is None
    assert seen == [False, True]


_BAR = re.compile(r"\d+%\||\d+/\d+ \[|it/s\]|frame/s\]|chunk/s\]")  # what a tqdm bar line carries


def _synthetic_prepare(tmp_path: Path, name: str, progress: bool, capfd) -> tuple[str, list[str]]:
    """Prepare the real synthetic mix (2 sequences of 3 frames at 64x48, rendered beforehand) into its own cache;
    returns the stderr of the prepare alone and the names of the finished folders (key16) per stage."""
    import torch

    from stages import GenerateConfig, generate_synthetic

    torch.set_num_threads(1)
    raw = tmp_path / "raw"
    if not raw.is_dir():
        generate_synthetic(raw, GenerateConfig(sequences=2, frames=3, width=64, height=48))
    cache = tmp_path / name
    cfg = compose(REPO / "configs", synthetic_overrides(raw, cache, 3, 64, 48, f"progress={str(progress).lower()}"))
    capfd.readouterr()  # drop what rendering printed
    res = runner.prepare(cfg, runner.RunOptions())
    err = capfd.readouterr().err
    assert res.ok, [(o.stage, o.state, o.message, o.failed) for o in res.outcomes]
    keys = sorted(f"{p.parent.name}/{p.name}" for p in cache.glob("synthetic/*/*") if not p.name.startswith("."))
    return err, keys


def test_progress_false_writes_no_bar_and_true_still_shows_the_stage_bars(tmp_path, capfd):
    quiet, keys_quiet = _synthetic_prepare(tmp_path, "cache_quiet", False, capfd)
    assert not _BAR.search(quiet) and "\r" not in quiet, quiet[-2000:]
    loud, keys_loud = _synthetic_prepare(tmp_path, "cache_loud", True, capfd)
    assert "rectify sequence_0000" in loud  # the rectify stage's own per-frame bar, not only the engine's
    assert _BAR.search(loud)
    assert len(keys_quiet) == 5 and keys_quiet == keys_loud  # runtime only: no cache key changed
