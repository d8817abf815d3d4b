"""A sequence whose GT camera never moves (no Sim(3) scale to score against) is the GT's failure, not the method's:
it has its own per-sequence field (`pose_gt_error`), summary field ('pose_gt_failed') and closing line. It used to be
counted under 'pose_failed' with the cameras the method lost, so "N sequence(s) had GT poses but every predicted
camera failed" counted it too."""

from __future__ import annotations

import json

import numpy as np
import pytest

from endo3r.data import open_dataset
from endo3r.data.layouts import write_layout
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.evaluation import evaluate
from endo3r.evaluation.evaluate import SequencePrediction, evaluate_sequences
from endo3r.evaluation.report import collect_rows


@pytest.fixture
def stereomis(tmp_path):
    """StereoMIS P1 (a moving GT camera) and P2 (a GT camera that only turns: its centre never moves)."""
    for index in (1, 2):
        clip = generate(SyntheticConfig(num_frames=4, width=64, height=48, rig="rectified", texture_face_px=32))
        if index == 2:
            clip.T_wc[:, :3, 3] = 0.0
        write_layout(clip, "stereomis", tmp_path / "raw", index=index)
    return tmp_path / "raw"


class _LosesTheFirstSequencesCameras:
    """Non-finite cameras on its first sequence (P1), a moving trajectory on the others."""

    size_hw = (48, 64)

    def __init__(self):
        self.calls = 0

    def __call__(self, images):
        n = len(list(images))
        T_wc = np.tile(np.eye(4), (n, 1, 1))
        T_wc[:, 0, 3] = np.arange(n) + 1.0
        if self.calls == 0:
            T_wc[:, :3, 3] = np.nan
        self.calls += 1
        return SequencePrediction(depth=np.full((n, 48, 64), 50.0), T_wc=T_wc)


def test_a_still_gt_camera_is_not_counted_as_a_lost_camera(stereomis):
    seqs = open_dataset("stereomis", stereomis, {})
    assert [s.id for s in seqs] == ["P1", "P2"]
    report = evaluate_sequences(seqs, _LosesTheFirstSequencesCameras(), "released", dataset="stereomis")
    assert report["overall"]["pose"] is None and report["failed"] == {}
    assert report["pose_failed"] == {"P1": "non-finite predicted T_wc at 4 frame(s): [0, 1, 2, 3]"}
    assert list(report["pose_gt_failed"]) == ["P2"] and "never moves" in report["pose_gt_failed"]["P2"]
    p1, p2 = report["sequences"]["P1"], report["sequences"]["P2"]
    assert p1["pose_gt_error"] is None and p2["pose_error"] is None and p2["pose"] is None


def test_the_cli_says_each_kind_on_its_own_line(stereomis, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(evaluate, "ReconstructorPredictor", lambda rec: _LosesTheFirstSequencesCameras())
    out = tmp_path / "ev"
    argv = ["dataset=stereomis", "frame_source=raw", f"root={stereomis}", "random_init=true", "model=tiny"]
    evaluate.main([*argv, "flow=null", f"out={out}"])
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["pose_failed"]) == ["P1"] and list(summary["pose_gt_failed"]) == ["P2"]
    printed = capsys.readouterr().out
    lines = [line for line in printed.splitlines() if line.startswith("WARNING")]
    lost = [line for line in lines if "a non-finite predicted camera" in line]
    still = [line for line in lines if "GT poses that cannot score any estimate" in line]
    assert len(lost) == 1 and lost[0].startswith("WARNING: 1 sequence(s) had GT poses") and "P2" not in lost[0]
    assert len(still) == 1 and "P2: " in still[0] and "never moves" in still[0] and "P1" not in still[0]
    assert "poses in 2" in printed  # both have GT poses, whichever side failed
    (row,) = collect_rows([out])  # the report reads the summary with its new field
    # P1 (the method lost its cameras) makes the row daggered, P2 (the data's still GT camera) is listed apart
    assert row.failed == ["P1"] and row.gt_still == ["P2"] and row.values["ate"] is None
