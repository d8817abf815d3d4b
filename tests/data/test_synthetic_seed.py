"""A negative seed is refused by `SyntheticConfig` naming the option (numpy said only "expected non-negative
integer", after the demo had loaded its model), and by the demo before its model loads."""

import pytest

import endo3r.demo
from endo3r.data.synthetic import SyntheticConfig, cli


def test_a_negative_seed_is_refused_naming_the_option():
    with pytest.raises(ValueError, match=r"SyntheticConfig\.seed: expected a non-negative integer, got -1"):
        SyntheticConfig(seed=-1)


def test_the_generator_cli_refuses_it_before_rendering(tmp_path, capsys):
    assert cli(["--seed", "-1", "--frames", "2", "--out", str(tmp_path / "clip")]) == 2
    assert "SyntheticConfig.seed: expected a non-negative integer" in capsys.readouterr().err
    assert not (tmp_path / "clip").exists()


def test_the_demo_refuses_it_before_the_model_loads(tmp_path, monkeypatch):
    def no_model(*args, **kwargs):
        raise AssertionError("the model was loaded before the seed was checked")

    monkeypatch.setattr(endo3r.demo, "load_network", no_model)
    with pytest.raises(ValueError, match=r"endo3r\.demo: seed=-1: expected an integer in 0\.\.2\*\*64-1"):
        endo3r.demo.main(["seed=-1", "frames=3", f"out={tmp_path / 'demo'}"])
