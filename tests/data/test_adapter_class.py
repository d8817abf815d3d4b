"""`adapter_class`: the one lookup of `source.adapter` that `open_dataset` and the stages share."""

from __future__ import annotations

import pytest

from endo3r.data import ADAPTERS, adapter_class, open_dataset
from endo3r.data.scared import ScaredDataset


def test_known_adapter_gives_its_class():
    assert adapter_class("scared") is ScaredDataset


def test_unknown_adapter_message_names_adapter_key_known_ones_and_hint(tmp_path):
    with pytest.raises(ValueError) as err:
        adapter_class("hamlin", "configs/datasets/h.yaml: source.adapter")
    msg = str(err.value)
    assert msg.startswith("configs/datasets/h.yaml: source.adapter: unknown adapter 'hamlin'")
    assert str(sorted(ADAPTERS)) in msg
    assert "endo3r/data/hamlin.py" in msg and "endo3r/data/__init__.py" in msg
    with pytest.raises(ValueError, match=r"^source\.adapter: unknown adapter 'hamlin'; expected one of"):
        open_dataset("hamlin", tmp_path)
