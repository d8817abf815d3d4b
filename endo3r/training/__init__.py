"""Lightning training of Endo3R on a dataset mix: `python -m endo3r.training.train mix=<mix> exp=<exp>`.

- `data.Endo3RDataModule`: webdataset pipelines over the `pack` shards, collated into the batch contract.
- `module.Endo3RLitModule`: the plain `Endo3R` network + `endo3r.losses.Criterion`, AdamW + warmup/cosine.
- `callbacks.EpochSeed`: reseeds the data mix every epoch.
- `train`: config composition (`compose`), the Trainer (`run`) and the command line (`main`); not imported here,
  so `python -m endo3r.training.train` runs it as a fresh module.
"""

from endo3r.training.callbacks import EpochSeed
from endo3r.training.data import DataConfig, Endo3RDataModule, collate, sample_to_contract
from endo3r.training.module import Endo3RLitModule, LossConfig, OptimConfig

__all__ = [
    "DataConfig",
    "Endo3RDataModule",
    "Endo3RLitModule",
    "EpochSeed",
    "LossConfig",
    "OptimConfig",
    "collate",
    "sample_to_contract",
]
