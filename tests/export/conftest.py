"""Reconstruction folders shared by the export tests that corrupt one copy each."""

from __future__ import annotations

import shutil

import pytest
from _gt_folder import gt_results, write_folder


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A good reconstruction folder of the 3-frame ground-truth clip, written once per test module: never modified."""
    out = tmp_path_factory.mktemp("rec") / "rec"
    write_folder(gt_results(), out)
    return out


@pytest.fixture
def folder(good, tmp_path):
    """A fresh copy of `good` (`tmp_path/rec`), for one test to corrupt."""
    return shutil.copytree(good, tmp_path / "rec")
