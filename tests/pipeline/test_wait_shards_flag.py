"""`prepare --wait-shards` takes seconds >= 0: before, a negative (or NaN) wait was accepted and silently meant
"do not wait"."""

from __future__ import annotations

import engine_toy
import pytest

from pipeline import cli


@pytest.mark.parametrize("value", ["-5", "nan"])
def test_a_negative_or_nan_wait_is_refused_naming_the_flag(tmp_path, capsys, value):
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=2)
    cfg = engine_toy.write_configs(tmp_path / "cfg", raw, tmp_path / "cache")
    assert cli.main(["prepare", "--configs-dir", str(cfg), "--shard", "0/2", "--wait-shards", value]) == 2
    err = capsys.readouterr().err
    wanted = f"--wait-shards must be a number of seconds >= 0 (0: do not wait), got {float(value)}"
    assert err == f"python -m pipeline prepare: error: {wanted}\n"
    assert not (tmp_path / "cache" / "alpha").exists()
