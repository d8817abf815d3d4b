"""The demo's `seed=` seeds the synthetic scene and torch (its random weights), whose seeds are 64-bit: one of
2**64 or more used to fail at `torch.manual_seed` with "Overflow when unpacking long long", naming no key. It is
refused naming seed= and the range, before the model loads; the largest 64-bit seed still gets there."""

from __future__ import annotations

import pytest

import endo3r.demo as demo
from endo3r.options import run_cli


class _Loaded(Exception):
    """Raised in place of loading the network: the options were accepted."""


@pytest.fixture
def no_model(monkeypatch):
    def load_network(cfg, prog):
        raise _Loaded(cfg.seed)

    monkeypatch.setattr(demo, "load_network", load_network)


@pytest.mark.parametrize("seed", [2**64, 2**70, -1])
def test_a_seed_out_of_64_bits_is_refused_naming_the_key(seed, tmp_path, capsys, no_model):
    argv = [f"seed={seed}", "frames=3", "random_init=true", f"out={tmp_path / 'out'}"]
    assert run_cli(demo.main, "endo3r.demo", argv) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"endo3r.demo: error: seed={seed}: expected an integer in 0..2**64-1 (it seeds the scene and torch's random "
        "weights; torch takes 64 bits)"
    )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("seed", [0, 2**64 - 1])
def test_a_64_bit_seed_reaches_the_model(seed, tmp_path, no_model):
    with pytest.raises(_Loaded, match=str(seed)):
        demo.main([f"seed={seed}", "frames=3", "random_init=true", f"out={tmp_path / 'out'}"])
