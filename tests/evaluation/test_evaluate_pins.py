"""`evaluate_sequences` combines the per-sequence pose numbers into the overall ones frame-weighted (DESIGN.md
section 8, as the depth side does): a plain mean over sequences would let a 4-frame clip count as much as a
40-frame one, and the overall ATE and RPE would then say little about the frames actually evaluated."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from endo3r.evaluation.evaluate import SequencePrediction, evaluate_sequences

H, W = 16, 20


def _seq(sid, n):
    def frames():
        for k in range(n):
            T = np.eye(4)
            T[:3, 3] = [k, 0.1 * k * k, 0.0]
            yield SimpleNamespace(
                index=k, image=np.zeros((H, W, 3), np.uint8), depth_gt=np.full((H, W), 50.0, np.float32), T_wc=T
            )

    return SimpleNamespace(id=sid, root="/data", dataset="synthetic", frames=frames)


class _Noisy:
    """Predicts GT poses plus noise whose size differs per sequence (so the per-sequence ATEs differ)."""

    size_hw = (H, W)

    def __init__(self):
        self.calls = 0

    def __call__(self, images):
        imgs = list(images)
        rng = np.random.default_rng(self.calls)
        self.calls += 1
        n = len(imgs)
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, 0, 3] = np.arange(n)
        T[:, 1, 3] = 0.1 * np.arange(n) ** 2
        T[:, :3, 3] += rng.normal(scale=0.05 if self.calls == 1 else 1.0, size=(n, 3))
        return SequencePrediction(depth=np.ones((n, H, W), np.float32), T_wc=T, pose_ok=None)


def test_overall_pose_metrics_are_frame_weighted_across_sequences():
    """DESIGN.md section 8 (and the depth side): per-sequence numbers combine frame-weighted; a plain mean over
    sequences would let a 4-frame clip count as much as a 40-frame one."""
    rep = evaluate_sequences([_seq("long", 40), _seq("short", 4)], _Noisy(), "released")
    per = {sid: s["pose"] for sid, s in rep["sequences"].items()}
    frames = {sid: p["frames"] for sid, p in per.items()}
    assert frames == {"long": 40, "short": 4}
    overall = rep["overall"]["pose"]
    assert overall["frames"] == 44 and overall["sequences"] == 2
    for k in ("ate", "rpe_trans", "rpe_rot_deg"):
        expect = sum(per[s][k] * frames[s] for s in per) / 44
        assert overall[k] == pytest.approx(expect, rel=1e-12), k
    assert per["long"]["ate"] != pytest.approx(per["short"]["ate"], rel=1e-3)
