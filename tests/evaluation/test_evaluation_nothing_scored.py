"""An evaluation with no ground truth to score against fails instead of writing a summary of empty columns, and the
closing line says how many sequences had ground-truth depth and poses."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from endo3r.data import open_dataset
from endo3r.data.layouts import write_layout
from endo3r.data.schema import DataError
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.evaluation import evaluate
from endo3r.evaluation.evaluate import SequencePrediction, evaluate_sequences


def _hamlyn(root, with_depth):
    clip = generate(SyntheticConfig(num_frames=3, width=64, height=48, rig="rectified", texture_face_px=32, seed=6))
    for index, depth in enumerate(with_depth, 1):
        folder = write_layout(clip, "hamlyn", root, index=index)
        if not depth:
            shutil.rmtree(folder / "depth01")
    return root


class _Flat:
    size_hw = (48, 64)

    def __call__(self, images):
        n = len(list(images))
        return SequencePrediction(depth=np.full((n, 48, 64), 50.0), T_wc=np.tile(np.eye(4), (n, 1, 1)))


def test_sequences_without_any_ground_truth_are_an_error_not_a_summary(tmp_path):
    seqs = open_dataset("hamlyn", _hamlyn(tmp_path, (False, False)), {})
    with pytest.raises(
        DataError,
        match=r"nothing was scored: none of the 2 sequence\(s\) read has ground-truth depth or ground-truth poses",
    ):
        evaluate_sequences(seqs, _Flat(), "released", dataset="hamlyn")


def test_one_sequence_with_depth_is_scored_and_counted(tmp_path):
    seqs = open_dataset("hamlyn", _hamlyn(tmp_path, (True, False)), {})
    report = evaluate_sequences(seqs, _Flat(), "released", dataset="hamlyn")
    assert report["overall"]["depth"]["released"]["frames"] == 3 and report["overall"]["pose"] is None


def _argv(root, out):
    return ["dataset=hamlyn", f"root={root}", "random_init=true", "model=tiny", "flow=null", f"out={out}"]


def test_the_cli_fails_without_writing_when_nothing_was_scored(tmp_path):
    root = _hamlyn(tmp_path / "raw", (False, False))
    with pytest.raises(DataError, match="nothing was scored"):
        evaluate.main(_argv(root, tmp_path / "ev"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]  # no out=, no staging folder left


def test_the_closing_line_counts_the_sequences_with_ground_truth(tmp_path, capsys):
    root = _hamlyn(tmp_path / "raw", (True, False))
    evaluate.main(_argv(root, tmp_path / "ev"))
    out = capsys.readouterr().out
    assert "ground truth: depth in 1 of the 2 scored sequence(s), poses in 0" in out, out
