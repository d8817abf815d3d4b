"""Training holds the run lock of each pack key it reads, as a prepare does, so `make gc` keeps those shards while
the training runs (a raw file touched meanwhile made the key unreachable, and gc deleted the shards under it)."""

from __future__ import annotations

import fcntl
import os

import pytest

from endo3r.training.data import find_pack_sources
from pipeline import compose
from pipeline.keys import HASH_CACHE_NAME, FileHashCache
from pipeline.plan import plan_dataset
from pipeline.units import UnitLocks


def test_reading_the_shards_holds_their_keys_run_lock(shards):
    find_pack_sources(shards.configs, "two", str(shards.cache), shards.overrides, 0)
    cfg = compose(shards.configs, ["mix=two", f"cache_root={shards.cache}", *shards.overrides])
    hashes = FileHashCache(cfg.cache_root / HASH_CACHE_NAME, readonly=True)
    for ds in cfg.datasets.values():
        run = UnitLocks(plan_dataset(cfg, ds, hashes).stages["pack"].dirs.lock).run
        fd = os.open(run, os.O_RDONLY)
        try:  # gc takes it exclusive to delete the key's folders: it must find it held
            with pytest.raises(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
