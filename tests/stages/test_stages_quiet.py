"""Rendering a generated dataset (`source.generate`) follows `progress`; an unknown adapter names its yaml key."""

from __future__ import annotations

import pytest

from stages import DatasetSource, GenerateConfig, generate_synthetic, make_source, resolved_options

GEN = {"sequences": 1, "frames": 2, "width": 32, "height": 24}


def test_generate_synthetic_without_progress_draws_no_bar(tmp_path, capfd):
    capfd.readouterr()
    generate_synthetic(tmp_path / "quiet", GenerateConfig(**GEN), progress=False)
    quiet = capfd.readouterr()
    assert "synthetic frames" not in quiet.err and "%|" not in quiet.err
    generate_synthetic(tmp_path / "loud", GenerateConfig(**GEN), progress=True)
    assert "synthetic frames" in capfd.readouterr().err  # the capture does see a bar when one is drawn


def test_materialize_passes_progress_to_the_renderer(tmp_path, capfd):
    source = make_source("synthetic", {"adapter": "synthetic_npz", "root": str(tmp_path / "raw"), "generate": GEN})
    assert isinstance(source, DatasetSource)
    capfd.readouterr()
    source.materialize(progress=False)
    assert "synthetic frames" not in capfd.readouterr().err
    assert source.units() == ["sequence_0000"]


@pytest.mark.parametrize("call", ["resolved_options", "units"])
def test_unknown_adapter_names_the_key_the_known_adapters_and_the_hint(tmp_path, call):
    source = make_source("mine", {"adapter": "scaredd", "root": str(tmp_path)})
    with pytest.raises(ValueError) as err:
        resolved_options("mine", source.cfg) if call == "resolved_options" else source.units()
    msg = str(err.value)
    assert "configs/datasets/mine.yaml: source.adapter" in msg and "'scaredd'" in msg
    assert "'scared'" in msg and "'c3vd'" in msg  # the known adapters
    assert "endo3r/data/scaredd.py" in msg and "ADAPTERS" in msg  # where a new adapter is registered
