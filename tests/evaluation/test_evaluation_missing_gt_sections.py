"""results.md (and the table evaluate prints) says in one line that a side was not scored, instead of a heading over
an empty table: Hamlyn has no GT poses, and the `### Pose` heading and column row came with no row under them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endo3r.data import open_dataset
from endo3r.data.layouts import write_layout
from endo3r.data.schema import Frame, Sequence
from endo3r.data.synthetic import SyntheticConfig, generate
from endo3r.evaluation.evaluate import SequencePrediction, evaluate_sequences, write_report

NO_POSES = "Pose: not scored, no sequence has ground-truth poses on every frame (and 3 frames or more)."
NO_DEPTH = "Depth: not scored, no sequence has ground-truth depth."

# a camera that turns a corner and climbs: no three centres on a line, so the Sim(3) fit is defined
CENTRES = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 5], [0, 0, 10]], dtype=np.float64)


def _poses(scale: float = 1.0) -> np.ndarray:
    T = np.tile(np.eye(4), (len(CENTRES), 1, 1))
    T[:, :3, 3] = scale * CENTRES
    return T


class _PosesOnly(Sequence):
    """GT camera on every frame, no GT depth (a tracked scope without a depth sensor)."""

    def __init__(self):
        super().__init__(dataset="synthetic", id="posed", root=Path("/nonexistent/posed"))

    def __len__(self) -> int:
        return len(CENTRES)

    def _iter_frames(self):
        for k, T in enumerate(_poses()):
            yield Frame(index=k, image=np.zeros((8, 10, 3), np.uint8), T_wc=T)


class _Predicts:
    """The GT trajectory at half the scale (ATE 0 after the Sim(3) fit), or a camera lost on every frame."""

    size_hw = (8, 10)
    input_fit = "resize"

    def __init__(self, lost: bool = False):
        self.lost = lost

    def __call__(self, images) -> SequencePrediction:
        n = sum(1 for _ in images)
        T = np.full((n, 4, 4), np.nan) if self.lost else _poses(0.5)[:n]
        return SequencePrediction(depth=np.ones((n, 8, 10)), T_wc=T)


def _results(report: dict, out: Path) -> str:
    write_report({**report, "config": {"dataset": "synthetic"}}, out)
    return (out / "results.md").read_text()


def test_data_without_gt_poses_gets_one_line_not_an_empty_pose_table(tmp_path):
    clip = generate(SyntheticConfig(num_frames=3, width=64, height=48, rig="rectified", texture_face_px=32, seed=6))
    write_layout(clip, "hamlyn", tmp_path / "raw", index=1)
    seqs = open_dataset("hamlyn", tmp_path / "raw", {})

    class Flat:
        size_hw = (48, 64)

        def __call__(self, images):
            n = sum(1 for _ in images)
            return SequencePrediction(depth=np.full((n, 48, 64), 50.0), T_wc=np.tile(np.eye(4), (n, 1, 1)))

    text = _results(evaluate_sequences(seqs, Flat(), "released", dataset="hamlyn"), tmp_path / "ev")
    assert "### Depth, protocol `released`" in text and "| rectified01 | 3 |" in text
    assert "### Pose" not in text and "snippet_ate" not in text
    assert text.endswith(NO_POSES + "\n"), text


def test_data_without_gt_depth_gets_one_line_not_empty_depth_tables(tmp_path):
    report = evaluate_sequences([_PosesOnly()], _Predicts(), "all", dataset="synthetic", snippet_length=2)
    assert report["overall"]["pose"]["ate"] < 1e-9  # the pose side is scored: only the depth side is missing
    text = _results(report, tmp_path / "ev")
    assert "### Depth" not in text and "abs_rel" not in text and "(EndoDAC's)" not in text
    assert text.startswith(NO_DEPTH + "\n\n### Pose (Sim(3)-aligned"), text
    assert "| posed | 5 |" in text and "| **all (frame-weighted)** | 5 |" in text


def test_every_camera_lost_is_said_in_the_pose_line(tmp_path):
    report = evaluate_sequences([_PosesOnly()], _Predicts(lost=True), "released", dataset="synthetic")
    text = _results(report, tmp_path / "ev")
    assert "### Pose" not in text
    assert text == (
        f"{NO_DEPTH}\n\nPose: not scored, 1 sequence(s) had GT poses but a non-finite predicted camera on some "
        "frame(s) (summary.json: pose_failed).\n"
    )
