"""Fixtures shared by the evaluation tests: real evaluation runs of tiny random models on one synthetic clip."""

import pytest
import torch

from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from endo3r.evaluation.evaluate import main as evaluate_main


@pytest.fixture
def no_model(monkeypatch):
    """Loading the model is what the checks of options, data and out= must come before: reaching it fails the test."""

    def refuse(*_args, **_kwargs):
        raise AssertionError("the model was loaded before the checks that do not need it")

    import endo3r.options

    monkeypatch.setattr(endo3r.options, "load_network", refuse)


@pytest.fixture(scope="session")
def runs(tmp_path_factory):
    """Two evaluation runs of random tiny models (different weights and memory policies) on one synthetic clip."""
    raw = tmp_path_factory.mktemp("synthetic_raw")
    save_npz(
        generate(SyntheticConfig(num_frames=4, width=96, height=64, texture_face_px=32, seed=5)),
        raw / "sequence_0005.npz",
    )
    outs = tmp_path_factory.mktemp("eval")
    dirs = []
    # two seeds of random_init: two different models (seed= makes each reproducible whatever ran before)
    with torch.random.fork_rng():
        for seed, policy in ((0, "endo3r"), (1, "spann3r")):
            out = outs / f"run_{policy}"
            evaluate_main(
                [
                    f"root={raw}",
                    "dataset=synthetic",
                    "frame_source=raw",
                    "random_init=true",
                    f"seed={seed}",
                    "model=tiny",
                    f"policy={policy}",
                    f"out={out}",
                    "protocol=all",
                    "max_frames=4",
                    "fps_frames=3",
                ]
            )
            dirs.append(out)
    return dirs
