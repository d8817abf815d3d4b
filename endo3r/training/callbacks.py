"""Training callbacks."""

from __future__ import annotations

import lightning as L


class EpochSeed(L.Callback):
    """Hands the epoch to the DataModule before each training epoch, so the mix draws differ between epochs.

    Lightning calls `set_epoch` only on samplers, and an IterableDataset loader has none; the hook runs before the
    epoch's loader iterator (and its workers) starts, so the workers copy the new seed.
    """

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        dm = trainer.datamodule
        if dm is not None and hasattr(dm, "set_epoch"):
            dm.set_epoch(trainer.current_epoch)
