"""Clips rendered once for all tests of this folder."""

import pytest
from _clips import make_clip


@pytest.fixture(scope="session")
def clip():
    return make_clip(seed=1)


@pytest.fixture(scope="session")
def clip_rect():
    return make_clip(seed=2, rig="rectified")
