"""95% Student-t intervals of the pose metrics: per sequence, pooled over sequences, in the summaries and tables."""

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from endo3r.data.schema import Frame, Sequence
from endo3r.evaluation.evaluate import SequencePrediction, evaluate_sequences, write_report
from endo3r.evaluation.metrics import t_interval
from endo3r.evaluation.pose import POSE_METRICS, PoseErrors, pool_pose_intervals, pose_errors, pose_metrics
from endo3r.evaluation.report import collect_rows, csv_report, load_summary, main, markdown_report

T_975_3 = 3.1824463052837078  # t_{0.975, 3}
T_975_4 = 2.7764451051977987  # t_{0.975, 4}
T_975_7 = 2.364624251592784  # t_{0.975, 7}
T_975 = {3: T_975_3, 4: T_975_4}
"""t_{0.975, df} by degrees of freedom, for the hand-computed intervals below."""
SIN = [0.6, 0.8, 0.0, 0.28, 0.96]
"""sin(beta_i) of the predicted camera turns (3-4-5 and 7-24-25 triangles, so every error below is exact)."""
COS = [0.8, 0.6, 1.0, 0.96, 0.28]
BETA_DEG = [math.degrees(math.atan2(s, c)) for s, c in zip(SIN, COS)] + [0.0]
"""Turn of each of the 6 predicted cameras about the optical axis z (the last one unturned)."""

# Snippets of 2 frames: GT step d (unit, in the xy-plane), predicted step Rz(-beta_i) d: the LS scale is cos(beta_i)
# and the snippet ATE sqrt(|d_perp|^2) / 2 = sin(beta_i) / 2. 6 frames give 4 snippets (start frames 0 .. N-3;
# the last pair, frames 4-5, is no snippet, as in the reference): 0.3, 0.4, 0, 0.14. By hand: mean 0.84 / 4 = 0.21,
# squared deviations 0.0081 + 0.0361 + 0.0441 + 0.0049 = 0.0932, var 0.0932 / 3, sem = sqrt(0.0932 / 12).
SNIPPET_SIN = SIN[:4]
SNIPPET_MEAN = 0.21
SNIPPET_HALF = T_975_3 * math.sqrt(0.0932 / 12)
# 1-frame pairs (the cameras sit on the GT centres, so the Sim(3) alignment is the identity): translation error
# |Rz(-beta) d - d| = 2 sin(beta / 2), squared 2 (1 - cos beta) -> 0.4, 0.8, 0, 0.08, 1.44. Mean 0.544 (RMSE
# sqrt(0.544)); squared deviations 0.020736 + 0.065536 + 0.295936 + 0.215296 + 0.802816 = 1.40032, var 0.35008,
# sem = sqrt(0.070016); the RMSE's half-width is the MSE's over 2 RMSE (delta method).
RPE_T_RMSE = math.sqrt(0.544)
RPE_T_HALF = T_975_4 * math.sqrt(0.070016) / (2 * RPE_T_RMSE)
# Rotation error of a 1-frame pair: the relative turn |beta_{i+1} - beta_i|. A 2-frame snippet averages the angles
# of its 2 accumulated poses (compute_re): the identity (0) and that turn, so half of it (first 4 pairs only).
TURNS = [abs(b - a) for a, b in zip(BETA_DEG[:-1], BETA_DEG[1:])]
SNIPPET_RE = [t / 2 for t in TURNS[:4]]


def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _known_pair() -> tuple[np.ndarray, np.ndarray]:
    """(T_wc_pred, T_wc_gt), 6 frames: GT unturned cameras on a staircase of unit steps in the xy-plane (x, y, x,
    ...), the prediction on the same centres, turned by BETA_DEG about z."""
    centres = np.zeros((6, 3))
    for i in range(1, 6):
        centres[i] = centres[i - 1] + (np.array([1.0, 0, 0]) if i % 2 else np.array([0, 1.0, 0]))
    gt = np.tile(np.eye(4), (6, 1, 1))
    gt[:, :3, 3] = centres
    pred = gt.copy()
    pred[:, :3, :3] = np.stack([_rz(b) for b in BETA_DEG])
    return pred, gt


def _by_hand(values) -> tuple[float, float]:
    """(mean, half-width) of the 95% t-interval of 4 or 5 values, from the textbook formulas."""
    x = [float(v) for v in values]
    mean = sum(x) / len(x)
    var = sum((v - mean) ** 2 for v in x) / (len(x) - 1)
    return mean, T_975[len(x) - 1] * math.sqrt(var / len(x))


def _random_trajectory(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        axis = rng.normal(size=3)
        angle = rng.uniform(2, 8)
        k = axis / np.linalg.norm(axis)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        a = math.radians(angle)
        step = np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K
        T[i, :3, :3] = T[i - 1, :3, :3] @ step
        T[i, :3, 3] = T[i - 1, :3, 3] + T[i - 1, :3, :3] @ rng.normal(0, 2.0, 3)
    return T


def test_known_snippet_and_pair_errors_give_the_hand_computed_intervals():
    pred, gt = _known_pair()
    errors = pose_errors(pred, gt, track_length=2)
    np.testing.assert_allclose(errors.snippet_ate, [s / 2 for s in SNIPPET_SIN], atol=1e-12)
    np.testing.assert_allclose(errors.rpe_trans**2, [2 * (1 - c) for c in COS], atol=1e-12)
    np.testing.assert_allclose(errors.snippet_re_deg, SNIPPET_RE, atol=1e-9)
    np.testing.assert_allclose(errors.rpe_rot_deg, TURNS, atol=1e-9)
    ci = errors.intervals()
    m = errors.metrics()
    # 4 snippets but 5 frame pairs: no single unit count or t for the record, each metric has its own
    assert ci["n"] is None and ci["t"] is None and ci["level"] == 0.95
    assert ci["samples"]["snippet_ate"]["n"] == 4 and ci["samples"]["rpe_trans"]["n"] == 5
    assert ci["metrics"]["ate"] is None and "ate" in ci["reason"]
    snip = ci["metrics"]["snippet_ate"]
    assert m.snippet_ate == pytest.approx(SNIPPET_MEAN, abs=1e-12)
    assert snip["half_width"] == pytest.approx(SNIPPET_HALF, rel=1e-9)
    # 0.21 - 0.2805 < 0: `lo` stops at 0 (an error is never negative)
    assert SNIPPET_MEAN < SNIPPET_HALF and (snip["lo"], snip["hi"]) == pytest.approx((0.0, SNIPPET_MEAN + SNIPPET_HALF))
    re_mean, re_half = _by_hand(SNIPPET_RE)
    assert m.snippet_re_deg == pytest.approx(re_mean, abs=1e-9)
    assert ci["metrics"]["snippet_re_deg"]["half_width"] == pytest.approx(re_half, rel=1e-9)
    assert m.rpe_trans == pytest.approx(RPE_T_RMSE, abs=1e-12)
    assert ci["metrics"]["rpe_trans"]["half_width"] == pytest.approx(RPE_T_HALF, rel=1e-9)
    assert ci["metrics"]["rpe_trans"]["lo"] == pytest.approx(RPE_T_RMSE - RPE_T_HALF, abs=1e-12)
    sq_mean, sq_half = _by_hand([t * t for t in TURNS])
    assert m.rpe_rot_deg == pytest.approx(math.sqrt(sq_mean), rel=1e-12)
    assert ci["metrics"]["rpe_rot_deg"]["half_width"] == pytest.approx(sq_half / (2 * math.sqrt(sq_mean)), rel=1e-9)
    assert "snippet" in ci["samples"]["snippet_ate"]["of"] and ci["samples"]["snippet_re_deg"]["n"] == 4
    json.loads(json.dumps(ci, allow_nan=False))
    # the refactored metrics are still the published ones
    assert pose_metrics(pred, gt, track_length=2) == m and m.ate == pytest.approx(0.0, abs=1e-12)


def test_zero_noise_trajectories_have_zero_half_widths():
    gt = _random_trajectory(9, seed=2)
    s, R = 0.01, _rz(70.0) @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    pred = gt.copy()
    pred[:, :3, :3] = R @ gt[:, :3, :3]
    pred[:, :3, 3] = s * gt[:, :3, 3] @ R.T + np.array([5.0, -3.0, 1.0])  # one Sim(3) of the GT
    errors = pose_errors(pred, gt)
    ci = errors.intervals()
    assert ci["samples"]["snippet_ate"]["n"] == 7 and ci["samples"]["rpe_trans"]["n"] == 8
    assert ci["n"] is None and ci["metrics"]["ate"] is None
    for name in ("rpe_trans", "rpe_rot_deg", "snippet_ate", "snippet_re_deg"):
        assert ci["metrics"][name]["half_width"] == pytest.approx(0.0, abs=1e-6), name
        assert getattr(errors.metrics(), name) == pytest.approx(0.0, abs=1e-6), name
    exact = pose_errors(gt, gt).intervals()  # identical trajectories: every error is 0 (the RMSE branch at 0)
    assert exact["metrics"]["rpe_trans"]["half_width"] == pytest.approx(0.0, abs=1e-12)


def test_pooling_is_the_interval_over_all_units_not_averaged_half_widths():
    pred, gt = _known_pair()
    rec = pose_errors(pred, gt, track_length=2).intervals()
    # two copies of the same four snippets: n 8, mean unchanged, squared deviations 2 * 0.0932, var 0.1864 / 7
    twice = pool_pose_intervals([rec, rec], {k: 0.0 if k == "ate" else SNIPPET_MEAN for k in POSE_METRICS})
    assert twice["samples"]["snippet_ate"]["n"] == 8 and twice["samples"]["rpe_trans"]["n"] == 10
    assert twice["n"] is None and twice["t"] is None
    half = T_975_7 * math.sqrt(0.1864 / 7 / 8)
    assert twice["metrics"]["snippet_ate"]["half_width"] == pytest.approx(half, rel=1e-9)
    assert twice["metrics"]["snippet_ate"]["hi"] == pytest.approx(SNIPPET_MEAN + half, abs=1e-12)
    # two different sequences: exactly the t-interval over the concatenated per-unit values
    other = pose_errors(_random_trajectory(7, seed=4), _random_trajectory(7, seed=5))
    mine = pose_errors(pred, gt, track_length=2)
    pooled = pool_pose_intervals([mine.intervals(), other.intervals()], dict.fromkeys(POSE_METRICS, 1.0))
    for name in ("snippet_ate", "snippet_re_deg"):  # snippets: the t-interval over all of them
        joint = t_interval(np.concatenate([mine.samples()[name], other.samples()[name]]))
        assert pooled["metrics"][name]["half_width"] == pytest.approx(joint.half_width, rel=1e-9), name
        assert pooled["samples"][name]["n"] == 4 + 5  # 6 and 7 frames
    for name in ("rpe_trans", "rpe_rot_deg"):  # the frame-weighted mean of two RMSEs (6 and 7 frames)
        sq = [mine.samples()[name], other.samples()[name]]
        v = [(w / 13) ** 2 * np.var(x, ddof=1) / (4 * len(x) * np.mean(x)) for w, x in zip((6, 7), sq)]
        df = sum(v) ** 2 / sum(vi**2 / (len(x) - 1) for vi, x in zip(v, sq))  # Welch-Satterthwaite
        t = scipy.stats.t.ppf(0.975, df)
        assert pooled["metrics"][name]["half_width"] == pytest.approx(t * math.sqrt(sum(v)), rel=1e-9), name
        assert pooled["metrics"][name]["df"] == pytest.approx(df, rel=1e-12) and 4 <= df <= 9
    # a weighted sequence of one frame pair has no variance estimate: no RPE interval rather than a narrow one
    short = pose_errors(pred[:2].repeat(2, 0)[:3], gt[:2].repeat(2, 0)[:3]).intervals()
    short["samples"]["rpe_trans"] = {**short["samples"]["rpe_trans"], "n": 1, "std": 0.0}
    mixed = pool_pose_intervals([mine.intervals(), short], dict.fromkeys(POSE_METRICS, 1.0), weights=[6, 1000])
    assert mixed["metrics"]["rpe_trans"] is None and "fewer than 2 frame pairs" in mixed["reason"]
    with pytest.raises(ValueError, match="2 weights for 1 records"):
        pool_pose_intervals([rec], dict.fromkeys(POSE_METRICS, 0.0), weights=[1, 2])
    with pytest.raises(ValueError, match="record 1 has no 'samples'"):
        pool_pose_intervals([rec, {"metrics": {}}], dict.fromkeys(POSE_METRICS, 0.0))


def test_the_overall_rpe_interval_is_that_of_the_printed_frame_weighted_mean():
    """Two sequences whose errors differ by 100x: the RMSE of all pairs pooled lies far above the printed
    frame-weighted mean of the two RMSEs; the interval is around the printed number (its size is checked against
    the analytic formula in the pooling test above)."""
    rng = np.random.default_rng(0)
    gt = _random_trajectory(50, seed=1)
    records, rmses = [], []
    for scale in (0.1, 10.0):
        pred = gt.copy()
        pred[:, :3, 3] += rng.normal(0, scale, (50, 3)).cumsum(0)  # drift: pairwise errors of size `scale`
        errors = pose_errors(pred, gt)
        records.append(errors.intervals())
        rmses.append(errors.metrics().rpe_trans)
    printed = float(np.mean(rmses))
    ci = pool_pose_intervals(records, dict.fromkeys(POSE_METRICS, printed), weights=[50, 50])["metrics"]["rpe_trans"]
    assert ci["lo"] < printed < ci["hi"]
    pooled_rmse = math.sqrt(np.mean([r["samples"]["rpe_trans"]["mean"] for r in records]))
    assert pooled_rmse > ci["hi"]  # an interval around the pooled RMSE would miss the printed number


def test_lower_bounds_stop_at_zero():
    one_bad = np.array([0.0, 0.0, 0.0, 0.0, 1.0])  # mean 0.2, RMSE 0.447: symmetric half-widths reach below 0
    zero = np.zeros(5)
    errors = PoseErrors(ate_residual=np.zeros(6), rpe_trans=one_bad, rpe_rot_deg=zero, snippet_ate=one_bad,
                        snippet_re_deg=zero)  # fmt: skip
    ci = errors.intervals()["metrics"]
    for name, centre in (("rpe_trans", math.sqrt(0.2)), ("snippet_ate", 0.2)):
        assert ci[name]["half_width"] > centre and ci[name]["lo"] == 0.0
        assert ci[name]["hi"] == pytest.approx(centre + ci[name]["half_width"])
    assert ci["rpe_rot_deg"] == {"half_width": 0.0, "lo": 0.0, "hi": 0.0}


# ----------------------------------------------------------------------------------------- evaluation end to end


class _PosedSequence(Sequence):
    """Frames in memory with GT T_wc and a constant GT depth."""

    def __init__(self, seq_id: str, T_wc: np.ndarray):
        super().__init__(dataset="synthetic", id=seq_id, root=Path("/nonexistent") / seq_id)
        self.T_wc = T_wc

    def __len__(self) -> int:
        return len(self.T_wc)

    def _iter_frames(self):
        for k, T in enumerate(self.T_wc):
            yield Frame(
                index=k, image=np.zeros((8, 10, 3), np.uint8), depth_gt=np.full((8, 10), 50.0, np.float32), T_wc=T
            )


class _KnownPoses:
    """Predicts the turned cameras of `_known_pair` and the GT depth (up to scale)."""

    size_hw = (8, 10)
    input_fit = "resize"

    def __call__(self, images) -> SequencePrediction:
        n = sum(1 for _ in images)
        return SequencePrediction(depth=np.full((n, 8, 10), 0.5), T_wc=_known_pair()[0][:n])


def test_summary_results_and_report_show_pose_intervals(tmp_path):
    gt = _known_pair()[1]
    seqs = [_PosedSequence("a", gt), _PosedSequence("b", gt)]
    report = evaluate_sequences(seqs, _KnownPoses(), "released", dataset="synthetic", snippet_length=2)
    write_report({**report, "config": {"dataset": "synthetic", "label": "known"}}, tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    seq_ci = summary["sequences"]["a"]["pose"]["ci95"]
    assert seq_ci["metrics"]["snippet_ate"]["half_width"] == pytest.approx(SNIPPET_HALF, rel=1e-9)
    overall = summary["overall"]["pose"]
    assert overall["frames"] == 12 and overall["snippet_ate"] == pytest.approx(SNIPPET_MEAN, abs=1e-12)
    # the overall pools both sequences' snippets (n 8), it does not average the two 4-snippet half-widths
    half8 = T_975_7 * math.sqrt(0.1864 / 7 / 8)
    assert overall["ci95"]["samples"]["snippet_ate"]["n"] == 8 and overall["ci95"]["metrics"]["ate"] is None
    assert overall["ci95"]["metrics"]["snippet_ate"]["half_width"] == pytest.approx(half8, rel=1e-9)
    rpe_half = overall["ci95"]["metrics"]["rpe_trans"]["half_width"]
    results = (tmp_path / "results.md").read_text()
    assert f"{SNIPPET_MEAN:.4f} ± {SNIPPET_HALF:.4f}" in results and f"{SNIPPET_MEAN:.4f} ± {half8:.4f}" in results
    assert f"{RPE_T_RMSE:.4f} ± {rpe_half:.4f}" in results
    loaded = load_summary(tmp_path / "summary.json")["overall"]["pose"]["ci95"]
    assert loaded["n"] is None and loaded["samples"]["rpe_trans"]["n"] == 10  # 8 snippets, 10 pairs: no one count

    text = main([str(tmp_path), "--ate", "snippet"])
    assert f"| {SNIPPET_MEAN:.3f} ± {half8:.3f} |" in text and f"| {RPE_T_RMSE:.3f} ± {rpe_half:.3f} |" in text
    assert "Pose ± :" in text
    (row,) = collect_rows([tmp_path])  # --ate full: the ATE has no interval, the RPE columns still do
    assert row.pose_intervals["ate"] is None
    assert (row.pose_interval_n, row.snippet_interval_n) == (10, 8)  # two sequences of 6 poses: 2 x 5 pairs, 2 x 4
    full = markdown_report([row])
    pose_table = full.split("### Pose")[1]
    assert f"| {row.values['ate']:.3f} | " in pose_table and f"{RPE_T_RMSE:.3f} ± {rpe_half:.3f}" in pose_table
    hidden = main([str(tmp_path), "--ate", "snippet", "--no-ci"])
    assert "±" not in hidden and f"| {SNIPPET_MEAN:.3f} |" in hidden
    record = next(csv.DictReader(io.StringIO(csv_report(collect_rows([tmp_path], ate="snippet")))))
    assert float(record["ate_mm_ci95"]) == overall["ci95"]["metrics"]["snippet_ate"]["half_width"]
    assert float(record["rpe_trans_mm_ci95"]) == rpe_half
    assert (record["pose_ci95_n"], record["snippet_ci95_n"]) == ("10", "8")
    assert next(csv.DictReader(io.StringIO(csv_report([row]))))["ate_mm_ci95"] == ""
    # a summary from before the pose intervals: means alone, empty CSV cells
    for where in (summary["overall"], *summary["sequences"].values()):
        where["pose"].pop("ci95")
    for where in (
        summary["overall"]["depth"]["released"],
        *(s["depth"]["released"] for s in summary["sequences"].values()),
    ):
        where.pop("ci95")
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "summary.json").write_text(json.dumps(summary))
    old = collect_rows([tmp_path / "old"], ate="snippet")
    assert old[0].pose_intervals == {} and "±" not in markdown_report(old, ate="snippet")
    assert next(csv.DictReader(io.StringIO(csv_report(old))))["rpe_trans_mm_ci95"] == ""


def test_a_malformed_pose_interval_record_names_the_file(tmp_path):
    gt = _known_pair()[1]
    report = evaluate_sequences([_PosedSequence("a", gt)], _KnownPoses(), "released", dataset="synthetic")
    write_report({**report, "config": {"dataset": "synthetic"}}, tmp_path)
    s = json.loads((tmp_path / "summary.json").read_text())
    s["overall"]["pose"]["ci95"]["metrics"]["rpe_trans"] = {"half_width": "0.1"}
    (tmp_path / "summary.json").write_text(json.dumps(s))
    with pytest.raises(ValueError, match=r"overall\.pose\.ci95\.metrics\.rpe_trans"):
        load_summary(tmp_path / "summary.json")


def test_a_two_frame_sequence_skips_its_pose_metrics_and_the_rest_is_scored(caplog):
    """N - 2 snippets need N >= 3: a 2-frame sequence gets no pose numbers (logged), its depth is still scored and
    the overall pose numbers are those of the other sequence."""
    gt = _known_pair()[1]
    seqs = [_PosedSequence("short", gt[:2]), _PosedSequence("long", gt)]
    with caplog.at_level("WARNING", logger="endo3r.evaluation.evaluate"):
        report = evaluate_sequences(seqs, _KnownPoses(), "released", dataset="synthetic", snippet_length=2)
    assert "sequence short" in caplog.text and "pose metrics skipped" in caplog.text
    short, long = report["sequences"]["short"], report["sequences"]["long"]
    assert not short.get("pose") and short["depth"]["released"]["frames"] == 2
    assert long["pose"]["snippet_ate"] == pytest.approx(SNIPPET_MEAN, abs=1e-12)
    overall = report["overall"]["pose"]
    assert overall["frames"] == 6 and overall["snippet_ate"] == pytest.approx(SNIPPET_MEAN, abs=1e-12)
    assert overall["ci95"]["metrics"]["snippet_ate"]["half_width"] == pytest.approx(SNIPPET_HALF, rel=1e-9)
