"""Raw-dataset adapters: `open_dataset(adapter, root, options)` lists a dataset's sequences.

Each adapter class takes `(root, options)` (options: the fields of its module's `Options` dataclass, as set
under `source.options` in `configs/datasets/<id>.yaml`) and has `sequences() -> list[Sequence]`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from endo3r.data.autolaparo import AutoLaparoDataset
from endo3r.data.c3vd import C3vdDataset
from endo3r.data.cholec80 import Cholec80Dataset
from endo3r.data.endomapper import EndomapperDataset
from endo3r.data.endovis17 import EndoVis17Dataset
from endo3r.data.endovis18 import EndoVis18Dataset
from endo3r.data.hamlyn import HamlynDataset
from endo3r.data.scared import ScaredDataset
from endo3r.data.schema import DataError, Frame, Sequence, StereoCalibration
from endo3r.data.stereomis import StereoMisDataset
from endo3r.data.synthetic_npz import SyntheticNpzDataset

ADAPTERS: dict[str, type] = {
    "scared": ScaredDataset,
    "hamlyn": HamlynDataset,
    "c3vd": C3vdDataset,
    "stereomis": StereoMisDataset,
    "endomapper": EndomapperDataset,
    "cholec80": Cholec80Dataset,
    "autolaparo": AutoLaparoDataset,
    "endovis17": EndoVis17Dataset,
    "endovis18": EndoVis18Dataset,
    "synthetic_npz": SyntheticNpzDataset,
}
"""Adapter name (`source.adapter` in a dataset yaml) -> adapter class."""


def open_dataset(adapter: str, root: Path, options: Mapping[str, Any] | None = None) -> list[Sequence]:
    """List the sequences of a raw dataset.

    Args:
        adapter: a key of `ADAPTERS`.
        root: the dataset's raw root folder.
        options: the adapter's `Options` fields (a dict or an omegaconf DictConfig), or None for defaults.

    Returns:
        The dataset's sequences, each read lazily.

    Raises:
        ValueError: unknown adapter or option.
        DataError: missing or malformed raw files.
    """
    if adapter not in ADAPTERS:
        raise ValueError(f"unknown adapter {adapter!r}; expected one of {sorted(ADAPTERS)}")
    if options is not None and not isinstance(options, dict):
        from omegaconf import DictConfig, OmegaConf

        if isinstance(options, DictConfig):
            options = OmegaConf.to_container(options, resolve=True)
    return ADAPTERS[adapter](Path(root), options).sequences()


__all__ = ["ADAPTERS", "DataError", "Frame", "Sequence", "StereoCalibration", "open_dataset"]
