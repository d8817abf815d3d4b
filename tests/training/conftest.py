"""Training-test fixtures: the tiny synthetic shards, made once per session."""

from __future__ import annotations

import pytest
from _train_shards import Shards, make_shards


@pytest.fixture(scope="session")
def shards(tmp_path_factory) -> Shards:
    return make_shards(tmp_path_factory.mktemp("training"))
