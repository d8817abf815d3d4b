"""95% Student-t intervals of the per-frame averages (EndoDAC's `scipy.stats.t.interval`): metrics, protocols,
summaries and the results tables."""

import csv
import io
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from endo3r.data.schema import Frame, Sequence
from endo3r.evaluation.evaluate import SequencePrediction, evaluate_sequences, write_report
from endo3r.evaluation.metrics import (
    DEPTH_METRICS,
    METRIC_RANGES,
    metric_intervals,
    regularized_incomplete_beta,
    student_t_ppf,
    t_interval,
)
from endo3r.evaluation.protocols import combine_sequences, evaluate_sequence
from endo3r.evaluation.report import collect_rows, csv_report, main, markdown_report

T_975_4 = 2.7764451051977987  # t_{0.975, 4}
T_975_1 = math.tan(0.475 * math.pi)  # df = 1 is the Cauchy distribution: t_q = tan(pi (q - 1/2))
FRACTIONS = [0.05, 0.1, 0.2, 0.3, 0.4]
"""Per frame: the share of pixels predicted twice too far (so AbsRel = the share, delta_k = 1 - the share)."""
# By hand: mean 0.21, squared deviations 0.0256 + 0.0121 + 0.0001 + 0.0081 + 0.0361 = 0.082, var = 0.082 / 4,
# sem = sqrt(0.0205 / 5) = sqrt(0.0041)
HALF_5 = T_975_4 * math.sqrt(0.0041)


def _strict_json(text: str):
    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


# ---------------------------------------------------------------------------------------------------------- metrics


def test_t_interval_of_five_values_by_hand():
    ci = t_interval([1.0, 2.0, 3.0, 4.0, 6.0])
    # mean 3.2; squared deviations 4.84 + 1.44 + 0.04 + 0.64 + 7.84 = 14.8; var 3.7; sem = sqrt(3.7 / 5)
    assert ci.n == 5 and ci.mean == pytest.approx(3.2, abs=1e-15)
    assert ci.t == pytest.approx(T_975_4, abs=1e-12)
    assert ci.half_width == pytest.approx(T_975_4 * math.sqrt(0.74), abs=1e-12)
    assert (ci.lo, ci.hi) == pytest.approx((3.2 - ci.half_width, 3.2 + ci.half_width), abs=1e-15)
    two = t_interval([0.05, 0.1])  # n = 2: sem = |a - b| / 2
    assert two.half_width == pytest.approx(T_975_1 * 0.025, rel=1e-12)
    assert t_interval([2.0, 2.0, 2.0]).half_width == 0.0


def test_t_interval_is_scipys_interval():
    stats = pytest.importorskip("scipy.stats")
    x = np.random.default_rng(3).normal(0.05, 0.01, 17)
    ci = t_interval(x)
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=np.mean(x), scale=stats.sem(x))  # EndoDAC's call
    assert (ci.lo, ci.hi) == pytest.approx((lo, hi), abs=1e-15) and ci.quantile == "scipy"


def test_undefined_intervals_are_none_and_bad_levels_raise():
    assert t_interval([0.3]) is None and t_interval([]) is None
    assert t_interval([0.1, float("nan"), 0.2]) is None
    with pytest.raises(ValueError, match="level"):
        t_interval([1.0, 2.0], level=1.0)
    with pytest.raises(ValueError, match="1-D"):
        t_interval(np.ones((2, 2)))
    with pytest.raises(ValueError, match="0 < q < 1"):
        student_t_ppf(1.0, 3)


def test_builtin_quantile_without_scipy_is_exact(monkeypatch):
    stats = pytest.importorskip("scipy.stats")
    cases = [(q, df) for df in (1, 2, 3, 4, 5, 8, 13, 30, 99, 1000, 25_000) for q in (0.6, 0.9, 0.95, 0.975, 0.995)]
    cases += [(0.025, 7), (0.5, 4), (0.5000001, 100_000)]
    want = [float(stats.t.ppf(q, df)) for q, df in cases]
    x = [0.051, 0.048, 0.060, 0.043, 0.055, 0.049]
    with_scipy = t_interval(x)
    monkeypatch.setitem(sys.modules, "scipy.stats", None)  # `from scipy.stats import t` now raises ImportError
    for (q, df), w in zip(cases, want):
        got, source = student_t_ppf(q, df)
        assert source == "builtin"
        assert got == pytest.approx(w, abs=1e-6 * max(1.0, abs(w))), (q, df)
    # closed forms: df = 1 (Cauchy), df = 2 (t = (2q - 1) / sqrt(2 q (1 - q)))
    assert student_t_ppf(0.975, 1)[0] == pytest.approx(T_975_1, rel=1e-10)
    assert student_t_ppf(0.975, 2)[0] == pytest.approx(0.95 / math.sqrt(2 * 0.975 * 0.025), rel=1e-10)
    assert student_t_ppf(0.975, 4)[0] == pytest.approx(T_975_4, rel=1e-10)
    without = t_interval(x)
    assert without.quantile == "builtin" and without.half_width == pytest.approx(with_scipy.half_width, rel=1e-9)


def test_incomplete_beta_closed_forms():
    # I_x(a, 1) = x^a and I_x(1, b) = 1 - (1 - x)^b
    assert regularized_incomplete_beta(2.5, 1.0, 0.3) == pytest.approx(0.3**2.5, rel=1e-12)
    assert regularized_incomplete_beta(1.0, 4.0, 0.8) == pytest.approx(1 - 0.2**4, rel=1e-12)
    assert regularized_incomplete_beta(3.0, 2.0, 0.0) == 0.0 and regularized_incomplete_beta(3.0, 2.0, 1.0) == 1.0


def test_metric_intervals_record_is_json_with_nulls():
    one = metric_intervals([{"abs_rel": 0.1, "rmse": 2.0}], ("abs_rel", "rmse"))
    assert one["n"] == 1 and one["metrics"] == {"abs_rel": None, "rmse": None} and "at least 2" in one["reason"]
    mixed = metric_intervals([{"a": 0.1, "b": float("nan")}, {"a": 0.3, "b": 1.0}], ("a", "b"), means={"a": 0.2})
    assert mixed["metrics"]["b"] is None and "['b']" in mixed["reason"]
    assert mixed["metrics"]["a"]["half_width"] == pytest.approx(T_975_1 * 0.1, rel=1e-12)
    _strict_json(json.dumps(mixed, allow_nan=False))


# -------------------------------------------------------------------------------------------------------- protocols


def _frame(fraction: float, shape=(8, 10), depth=50.0) -> tuple[np.ndarray, np.ndarray]:
    """(prediction, GT): constant GT, the first `fraction` of the pixels predicted twice too far.

    With fraction < 1/2 the medians of prediction and GT are both `depth`, so every median scale is exactly 1 and
    the frame's AbsRel is the fraction."""
    gt = np.full(shape, depth)
    pred = gt.copy()
    pred.flat[: round(fraction * gt.size)] *= 2.0
    return pred, gt


def _assert_five_frame_interval(ci: dict, means: dict):
    assert ci["n"] == 5 and ci["t"] == pytest.approx(T_975_4, abs=1e-12) and ci["reason"] is None
    for name in ("abs_rel", "delta1", "delta3"):
        entry = ci["metrics"][name]
        assert entry["half_width"] == pytest.approx(HALF_5, rel=1e-9), name
        assert entry["lo"] == pytest.approx(means[name] - HALF_5, abs=1e-12)
        assert entry["hi"] == pytest.approx(means[name] + HALF_5, abs=1e-12)
    assert means["abs_rel"] == pytest.approx(0.21, abs=1e-12) and means["delta1"] == pytest.approx(0.79, abs=1e-12)


@pytest.mark.parametrize("name", ["released", "per_frame_median"])
def test_sequence_and_frame_weighted_intervals_by_hand(name):
    frames = [_frame(f) for f in FRACTIONS]
    one = evaluate_sequence([p for p, _ in frames], [g for _, g in frames], name)
    _assert_five_frame_interval(one.intervals(), one.metrics)
    # split 2 + 3: the frame-weighted overall pools the frames, so it has the same five-frame interval
    a = evaluate_sequence([p for p, _ in frames[:2]], [g for _, g in frames[:2]], name)
    b = evaluate_sequence([p for p, _ in frames[2:]], [g for _, g in frames[2:]], name)
    assert a.intervals()["metrics"]["abs_rel"]["half_width"] == pytest.approx(T_975_1 * 0.025, rel=1e-9)
    overall = combine_sequences([a, b])
    _assert_five_frame_interval(overall["ci95"], overall)
    single = evaluate_sequence([frames[0][0]], [frames[0][1]], name)
    assert single.intervals()["metrics"] == dict.fromkeys(DEPTH_METRICS) and single.intervals()["n"] == 1
    assert combine_sequences([single])["ci95"]["metrics"]["rmse"] is None


def test_results_without_per_frame_metrics_get_no_interval():
    frames = [_frame(f) for f in FRACTIONS[:3]]
    res = evaluate_sequence([p for p, _ in frames], [g for _, g in frames], "released")
    res.per_frame = []  # as a caller that built its own result might
    ci = combine_sequences([res])["ci95"]
    assert ci["n"] == 3 and ci["metrics"]["abs_rel"] is None and "0 of 3" in ci["reason"]


# ----------------------------------------------------------------------------------------- evaluation end to end


class _MemorySequence(Sequence):
    """Frames held in memory: constant-depth GT, no camera poses."""

    def __init__(self, seq_id: str, gts: list[np.ndarray]):
        super().__init__(dataset="synthetic", id=seq_id, root=Path("/nonexistent") / seq_id)
        self.gts = gts

    def __len__(self) -> int:
        return len(self.gts)

    def _iter_frames(self):
        for k, g in enumerate(self.gts):
            yield Frame(index=k, image=np.zeros((*g.shape, 3), np.uint8), depth_gt=g.astype(np.float32))


class _KnownErrors:
    """Predicts the `_frame` pattern of each sequence, at the GT's own size (nothing cropped or resampled)."""

    size_hw = (8, 10)
    input_fit = "resize"

    def __init__(self, preds: dict[str, list[np.ndarray]]):
        self.preds = preds
        self.seq = iter(preds)

    def __call__(self, images) -> SequencePrediction:
        n = sum(1 for _ in images)
        depth = np.stack(self.preds[next(self.seq)][:n]) * 0.01  # another scale: the protocols must align it
        return SequencePrediction(depth=depth, T_wc=np.tile(np.eye(4), (n, 1, 1)))


def test_evaluation_writes_the_intervals_consistently(tmp_path):
    frames = [_frame(f) for f in FRACTIONS]
    seqs = [_MemorySequence("a", [g for _, g in frames[:2]]), _MemorySequence("b", [g for _, g in frames[2:]])]
    predictor = _KnownErrors({"a": [p for p, _ in frames[:2]], "b": [p for p, _ in frames[2:]]})
    report = evaluate_sequences(seqs, predictor, ["released", "per_frame_median"], dataset="synthetic")
    write_report({**report, "config": {"dataset": "synthetic", "label": "known"}}, tmp_path)
    summary = _strict_json((tmp_path / "summary.json").read_text())
    for proto in ("released", "per_frame_median"):
        overall = summary["overall"]["depth"][proto]
        _assert_five_frame_interval(overall["ci95"], overall)
        seq_a = _strict_json((tmp_path / "sequences" / "a.json").read_text())["depth"][proto]
        assert seq_a["ci95"]["n"] == seq_a["frames"] == 2
        assert seq_a["ci95"]["metrics"]["abs_rel"]["half_width"] == pytest.approx(T_975_1 * 0.025, rel=1e-9)
        assert summary["sequences"]["b"]["depth"][proto]["ci95"]["n"] == 3
    assert f"0.2100 ± {HALF_5:.4f}" in (tmp_path / "results.md").read_text()
    # the report prints them after the mean, has them as CSV columns, and hides them on request
    (row,) = collect_rows([tmp_path], protocol="per_frame_median")
    assert row.interval_frames == 5 and row.intervals["abs_rel"] == pytest.approx(HALF_5, rel=1e-9)
    text = main([str(tmp_path), "--protocol", "per_frame_median"])
    assert f"| 0.210 ± {HALF_5:.3f} |" in text and f"| 0.790 ± {HALF_5:.3f} |" in text and "Depth ± :" in text
    hidden = markdown_report([row], "per_frame_median", ci=False)
    assert "±" not in hidden and "| 0.210 |" in hidden
    record = next(csv.DictReader(io.StringIO(csv_report([row]))))
    assert (
        float(record["abs_rel_ci95"])
        == summary["overall"]["depth"]["per_frame_median"]["ci95"]["metrics"]["abs_rel"]["half_width"]
    )
    assert int(record["depth_ci95_n"]) == 5 and float(record["abs_rel"]) == pytest.approx(0.21, abs=1e-12)


def test_cli_runs_record_intervals_over_their_frames(runs, tmp_path):
    """The real CLI on a tiny random model: every protocol's intervals are over its frames, the one sequence's
    intervals are the overall ones, and the report shows exactly the recorded half-widths."""
    stats = pytest.importorskip("scipy.stats")
    summary = _strict_json((runs[0] / "summary.json").read_text())
    seq = _strict_json((runs[0] / "sequences" / "sequence_0005.json").read_text())
    for proto, overall in summary["overall"]["depth"].items():
        ci = overall["ci95"]
        assert ci["n"] == overall["frames"] == 4 and ci["quantile"] == "scipy"
        assert ci["t"] == pytest.approx(float(stats.t.ppf(0.975, 3)), abs=1e-12)
        for m in DEPTH_METRICS:
            entry = ci["metrics"][m]
            assert seq["depth"][proto]["ci95"]["metrics"][m] == pytest.approx(entry, abs=1e-12)
            assert entry["half_width"] >= 0.0
            # centred on the printed value, stopping at the metric's range (delta <= 1, errors >= 0)
            low, high = METRIC_RANGES[m]
            assert entry["hi"] == pytest.approx(min(high, overall[m] + entry["half_width"]), abs=1e-12)
            assert entry["lo"] == pytest.approx(max(low, overall[m] - entry["half_width"]), abs=1e-12)
        assert ci["metrics"]["abs_rel"]["half_width"] > 0  # a random model's frames really differ
    text = main([str(runs[0])])
    d = summary["overall"]["depth"]["released"]
    assert f"{d['abs_rel']:.3f} ± {d['ci95']['metrics']['abs_rel']['half_width']:.3f}" in text
    assert f"{d['rmse']:.3f} ± {d['ci95']['metrics']['rmse']['half_width']:.3f}" in text
    assert "±" not in main([str(runs[0]), "--no-ci"])
    # a summary from before the intervals: means alone, empty CSV cells
    old = json.loads((runs[0] / "summary.json").read_text())
    del old["overall"]["depth"]["released"]["ci95"]
    del old["overall"]["pose"]["ci95"]
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "summary.json").write_text(json.dumps(old))
    rows = collect_rows([tmp_path / "old"])
    assert rows[0].intervals == {} and "±" not in markdown_report(rows)
    assert next(csv.DictReader(io.StringIO(csv_report(rows))))["rmse_mm_ci95"] == ""


def test_a_malformed_interval_record_names_the_file(runs, tmp_path):
    from endo3r.evaluation.report import load_summary

    s = json.loads((runs[0] / "summary.json").read_text())
    s["overall"]["depth"]["released"]["ci95"]["metrics"]["rmse"] = {"half_width": "0.1"}
    path = tmp_path / "summary.json"
    path.write_text(json.dumps(s))
    with pytest.raises(ValueError, match=rf"{path}: .*overall\.depth\.released\.ci95\.metrics\.rmse"):
        load_summary(path)


def test_interval_bounds_stop_at_the_metrics_range():
    frames = [{"abs_rel": 0.0, "delta1": 1.0}] * 4 + [{"abs_rel": 1.0, "delta1": 0.0}]
    ci = metric_intervals(frames, ("abs_rel", "delta1"))["metrics"]
    for name in ("abs_rel", "delta1"):
        assert ci[name]["half_width"] > 0.5  # symmetric, as printed
    assert ci["abs_rel"]["lo"] == 0.0 and ci["abs_rel"]["hi"] == pytest.approx(0.2 + ci["abs_rel"]["half_width"])
    assert ci["delta1"]["hi"] == 1.0 and ci["delta1"]["lo"] == pytest.approx(0.8 - ci["delta1"]["half_width"])
