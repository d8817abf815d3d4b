"""A run whose every predicted camera failed (non-finite T_wc, e.g. diverged weights) on sequences with GT poses is
scored: the failures are its result, written under 'pose_failed'. It used to be taken for a run without ground truth
("nothing was scored") and stop without its summary."""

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


@pytest.fixture
def stereomis(tmp_path):
    """One StereoMIS sequence: GT poses on every frame, no GT depth."""
    clip = generate(SyntheticConfig(num_frames=4, width=64, height=48, rig="rectified", texture_face_px=32, seed=3))
    write_layout(clip, "stereomis", tmp_path / "raw", index=1)
    return tmp_path / "raw"


class _LostCamera:
    size_hw = (48, 64)

    def __call__(self, images):
        n = len(list(images))
        T_wc = np.tile(np.eye(4), (n, 1, 1))
        T_wc[:, :3, 3] = np.nan
        return SequencePrediction(depth=np.full((n, 48, 64), 50.0), T_wc=T_wc)


def test_every_camera_failing_is_a_result_not_a_missing_ground_truth(stereomis):
    seqs = open_dataset("stereomis", stereomis, {})
    report = evaluate_sequences(seqs, _LostCamera(), "released", dataset="stereomis")
    assert report["overall"]["pose"] is None and report["failed"] == {}
    assert list(report["pose_failed"]) == ["P1"]
    assert report["pose_failed"]["P1"] == "non-finite predicted T_wc at 4 frame(s): [0, 1, 2, 3]"


def test_the_cli_writes_the_summary_and_says_the_cameras_failed(stereomis, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(evaluate, "ReconstructorPredictor", lambda rec: _LostCamera())
    out = tmp_path / "ev"
    argv = [
        "dataset=stereomis",
        "frame_source=raw",
        f"root={stereomis}",
        "random_init=true",
        "model=tiny",
        "flow=null",
        f"out={out}",
    ]
    evaluate.main(argv)
    summary = (out / "summary.json").read_text()
    assert '"pose_failed"' in summary and "non-finite predicted T_wc" in summary
    printed = capsys.readouterr().out
    assert "1 sequence(s) had GT poses but a non-finite predicted camera on some frame(s)" in printed, printed


class _LosesOneCamera(_LostCamera):
    def __call__(self, images):
        pred = super().__call__(images)
        pred.T_wc[:, :3, 3] = np.arange(len(pred.T_wc))[:, None] * 1.0
        pred.T_wc[2, 0, 3] = np.nan
        return pred


def test_one_lost_camera_is_not_said_to_be_every_camera(stereomis, tmp_path):
    """The closing line and results.md said "every predicted camera failed" of a sequence with one NaN frame."""
    seqs = open_dataset("stereomis", stereomis, {})
    report = evaluate_sequences(seqs, _LosesOneCamera(), "released", dataset="stereomis")
    assert report["pose_failed"] == {"P1": "non-finite predicted T_wc at 1 frame(s): [2]"}
    (line,) = [line for line in evaluate.markdown_table(report).splitlines() if line.startswith("Pose:")]
    assert line == (
        "Pose: not scored, 1 sequence(s) had GT poses but a non-finite predicted camera on some frame(s) "
        "(summary.json: pose_failed)."
    )


def test_lost_cameras_without_gt_poses_or_depth_still_stop_the_run(tmp_path):
    clip = generate(SyntheticConfig(num_frames=4, width=64, height=48, rig="rectified", texture_face_px=32, seed=3))
    shutil.rmtree(write_layout(clip, "hamlyn", tmp_path) / "depth01")  # Hamlyn has no poses: no GT at all
    seqs = open_dataset("hamlyn", tmp_path, {})
    with pytest.raises(DataError, match=r"nothing was scored: none of the 1 sequence\(s\)"):
        evaluate_sequences(seqs, _LostCamera(), "released", dataset="hamlyn")
