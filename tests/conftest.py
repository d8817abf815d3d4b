"""Shared pytest setup: CPU-only, single-threaded, deterministic; `gpu` tests skip without CUDA."""

import os

import pytest

# Two cores are shared by the whole suite; oversubscription makes torch and OpenCV much slower, not faster.
os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_configure(config):
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def pytest_collection_modifyitems(config, items):
    import torch

    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs CUDA")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)
