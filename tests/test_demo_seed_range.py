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
        f"endo3r.demo: error: seed={seed}: expected an integer in 0..2**64-1 (torch takes 64-bit seeds)"
    )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("seed", [0, 2**64 - 1])
def test_a_64_bit_seed_reaches_the_model(seed, tmp_path, no_model):
    with pytest.raises(_Loaded, match=str(seed)):
        demo.main([f"seed={seed}", "frames=3", "random_init=true", f"out={tmp_path / 'out'}"])


def test_reconstruct_names_a_random_init_seed_out_of_64_bits(tmp_path, capsys):
    import cv2
    import numpy as np

    from endo3r import reconstruct

    frames = tmp_path / "frames"  # scanned, never run: the seed is refused while the network is built
    frames.mkdir()
    for i in range(2):
        cv2.imwrite(str(frames / f"{i:06d}.png"), np.full((32, 40, 3), 60 * i, np.uint8))
    argv = [f"input={frames}", "random_init=true", "model=tiny", f"seed={2**64}", f"out={tmp_path / 'out'}"]
    assert run_cli(reconstruct.main, "endo3r.reconstruct", argv) != 0
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"endo3r.reconstruct: error: seed={2**64}: expected an integer in 0..2**64-1 (torch takes 64-bit seeds)"
    )
