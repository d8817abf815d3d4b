"""What a dry run (and `status`) says would be reused when an older key's units are not all sound: a damaged unit,
a unit whose digest changed, a manifest naming another key, or an unfinished input under `--no-reuse`. A real
prepare rereads the donor record when it adopts a unit, so it comes out right either way; these pin that the
dry run promises no more than the real run then does, beyond the all-good path the other reuse tests cover."""

from __future__ import annotations

from test_engine_run import Toy


def _reused(res) -> dict[str, list[str]]:
    return {o.stage: list(o.reused) for o in res.outcomes}


def _change(toy: Toy, unit: str) -> None:
    (toy.raw / unit / "f0.txt").write_text("1000")  # a new value and a new size


def test_dry_run_does_not_offer_a_damaged_unit_of_a_finished_old_key(tmp_path):
    toy = Toy(tmp_path, n_units=3)
    assert toy.run().ok
    (toy.final("count") / "u0" / "value.txt").write_text("a 1\n\n")  # another size than its record
    _change(toy, "u1")
    res = toy.run(dry_run=True)
    assert _reused(res)["count"] == ["u2"]  # the real run reruns u0 (test_a_damaged_old_unit_is_not_reused)


def test_dry_run_does_not_offer_a_partial_folders_unit_whose_digest_changed(tmp_path):
    toy = Toy(tmp_path, n_units=3)
    assert not toy.run("stages.count.runtime.fail_units=[u2]").ok  # old partial key folder: u0 and u1 recorded
    _change(toy, "u1")  # u1's own input changed: its old record must not be reused
    res = toy.run(dry_run=True)
    assert _reused(res)["count"] == ["u0"]
    toy.reset_calls()
    res = toy.run()
    assert res.ok and toy.called("count") == ["u1", "u2"]  # what the real run does


def test_a_manifest_of_another_key_vouches_for_nothing(tmp_path):
    toy = Toy(tmp_path, n_units=3)
    assert toy.run().ok
    old = toy.final("count")
    old.rename(old.with_name("0123456789abcdef"))  # its manifest names another key than the folder
    _change(toy, "u1")
    res = toy.run(dry_run=True)
    assert _reused(res)["count"] == []


def test_no_reuse_dry_run_promises_no_reuse_behind_an_unfinished_input(tmp_path):
    toy = Toy(tmp_path, n_units=3)
    assert toy.run().ok
    _change(toy, "u1")
    # the new key of `count` stops part-way: its partial folder holds u0 and u2, so `double`'s units u0 and u2 can be
    # digested in a dry run although `count` is unfinished
    assert not toy.run("stages.count.runtime.fail_units=[u1]").ok
    assert _reused(toy.run(dry_run=True))["double"] == ["u0", "u2"]
    res = toy.run(dry_run=True, reuse=False)  # --no-reuse: nothing may be promised from older keys
    assert _reused(res)["double"] == []
