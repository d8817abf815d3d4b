"""`python -m endo3r.evaluation.report` on summaries written by the real evaluation CLI (tiny synthetic dataset)."""

import csv
import io
import json
import math

import pytest

from endo3r.evaluation.report import ReportRow, collect_rows, csv_report, load_summary, main, markdown_report

DEPTH = [("abs_rel", 3, False), ("sq_rel", 3, False), ("rmse", 3, False), ("rmse_log", 3, False), ("delta1", 3, True)]
POSE = [("ate", 3, False), ("rpe_rot_deg", 3, False), ("rpe_trans", 3, False)]


def _tables(markdown: str) -> dict[str, list[list[str]]]:
    """Section title -> body rows of the table right under it, cells stripped (header and rule lines dropped)."""
    out: dict[str, list[list[str]]] = {}
    title = None
    for line in markdown.splitlines():
        if line.startswith("### "):
            title = line[4:]
            out[title] = []
        elif title is not None and line.startswith("|"):
            out[title].append([c.strip() for c in line.strip().strip("|").split("|")])
        elif title is not None and out[title]:
            title = None  # the table under the title has ended
    return {k: [r for r in v[1:] if not r[0].startswith("---")] for k, v in out.items()}


def _mean_text(cell: str) -> str:
    """The printed mean of a cell ('**0.052** ± 0.004' -> '0.052')."""
    return cell.split(" ± ")[0].strip("*")


def _number(cell: str) -> tuple[float, bool]:
    bold = cell.startswith("**")
    return float(_mean_text(cell)), bold


def _expected(values, decimals, higher):
    vals = [round(v, decimals) for v in values]
    return max(vals) if higher else min(vals)


def test_tables_match_summaries_and_bold_the_best(runs, tmp_path):
    md_path, csv_path = tmp_path / "t" / "table.md", tmp_path / "table.csv"
    md_path.parent.mkdir()  # the report writes into a folder that exists; it makes none
    text = main([str(runs[0]), str(runs[1]), "--out", str(md_path), "--csv", str(csv_path)])
    assert md_path.read_text() == text
    summaries = [json.loads((r / "summary.json").read_text()) for r in runs]
    tables = _tables(text)
    depth_rows = next(v for k, v in tables.items() if k.startswith("Depth (protocol `released`)"))
    pose_rows = next(v for k, v in tables.items() if k.startswith("Pose (Sim(3)"))
    assert [r[:2] for r in depth_rows] == [
        ["synthetic", "random-init tiny"],
        ["synthetic", "random-init tiny (spann3r)"],
    ]
    assert [r[:2] for r in pose_rows] == [r[:2] for r in depth_rows]
    columns = [
        (depth_rows, 2 + i, [s["overall"]["depth"]["released"][k] for s in summaries], d, hi)
        for i, (k, d, hi) in enumerate(DEPTH)
    ]
    columns.append((depth_rows, 7, [s["fps"]["with_flow"]["fps"] for s in summaries], 2, True))
    columns += [
        (pose_rows, 2 + i, [s["overall"]["pose"][k] for s in summaries], d, hi) for i, (k, d, hi) in enumerate(POSE)
    ]
    differing = 0
    for rows, col, values, decimals, higher in columns:
        best = _expected(values, decimals, higher)
        differing += len({round(v, decimals) for v in values}) > 1
        for row, value in zip(rows, values):
            printed, bold = _number(row[col])
            assert printed == pytest.approx(round(value, decimals), abs=0.6 * 10**-decimals)
            assert len(_mean_text(row[col]).split(".")[1]) == decimals
            assert bold == (round(value, decimals) == best), (col, row)
    assert differing >= 3  # the two models really differ, so the bold test means something

    parsed = list(csv.DictReader(io.StringIO(csv_path.read_text())))
    assert [p["method"] for p in parsed] == ["random-init tiny", "random-init tiny (spann3r)"]
    for p, s in zip(parsed, summaries):
        d, pose = s["overall"]["depth"]["released"], s["overall"]["pose"]
        assert float(p["abs_rel"]) == d["abs_rel"] and float(p["sq_rel_mm"]) == d["sq_rel"]
        assert float(p["rmse_mm"]) == d["rmse"] and float(p["rmse_log"]) == d["rmse_log"]
        assert float(p["delta1"]) == d["delta1"] and float(p["fps"]) == s["fps"]["with_flow"]["fps"]
        assert float(p["ate_mm"]) == pose["ate"] and float(p["rpe_trans_mm"]) == pose["rpe_trans"]
        assert float(p["rpe_rot_deg"]) == pose["rpe_rot_deg"]
        assert int(p["depth_frames"]) == d["frames"] == 4 and p["fps_kind"] == "with_flow" and p["flow"] == "dis"
        assert p["dataset"] == "synthetic" and p["device"] == "cpu"


def test_options_labels_protocol_snippet_and_missing(runs, tmp_path):
    summaries = [json.loads((r / "summary.json").read_text()) for r in runs]
    # an older-style run: no pose, no fps, no config (as the function-level API writes it)
    old = json.loads((runs[0] / "summary.json").read_text())
    old["overall"]["pose"] = None
    for key in ("fps", "config", "weights", "device"):
        old.pop(key)
    (tmp_path / "nested" / "mine").mkdir(parents=True)
    (tmp_path / "nested" / "mine" / "summary.json").write_text(json.dumps(old))
    text = main(
        [
            str(runs[0]),
            str(runs[1]),
            str(tmp_path / "nested"),
            "--label",
            "A",
            "--label",
            "B",
            "--label",
            "C",
            "--protocol",
            "per_frame_median",
            "--ate",
            "snippet",
            "--fps",
            "without_flow",
        ]
    )
    tables = _tables(text)
    depth = next(v for k, v in tables.items() if k.startswith("Depth (protocol `per_frame_median`)"))
    pose = next(v for k, v in tables.items() if k.startswith("Pose (5-frame snippet"))
    assert [r[1] for r in depth] == ["A", "B", "C"]
    for row, s in zip(depth, summaries + [old]):
        assert _number(row[2])[0] == pytest.approx(s["overall"]["depth"]["per_frame_median"]["abs_rel"], abs=6e-4)
    assert _number(depth[0][7])[0] == pytest.approx(summaries[0]["fps"]["without_flow"]["fps"], abs=6e-3)
    assert depth[2][7] == "-" and pose[2][2:] == ["-", "-", "-"]
    assert _number(pose[1][2])[0] == pytest.approx(summaries[1]["overall"]["pose"]["snippet_ate"], abs=6e-4)
    # the recorded label, then the folder name when nothing else is recorded
    rows = collect_rows([runs[0], tmp_path / "nested"])
    assert [r.label for r in rows] == ["random-init tiny", "mine"]
    assert rows[1].dataset == "synthetic" and rows[1].values["fps"] is None and rows[1].values["ate"] is None
    assert next(csv.DictReader(io.StringIO(csv_report(rows[1:]))))["ate_mm"] == ""
    labelled = json.loads((runs[1] / "summary.json").read_text())
    labelled["config"]["label"] = "Endo3R (ours)"
    (tmp_path / "lab").mkdir()
    (tmp_path / "lab" / "summary.json").write_text(json.dumps(labelled))
    assert collect_rows([tmp_path / "lab"])[0].label == "Endo3R (ours)"
    # same recorded name on one dataset: told apart by folder; the same explicit label twice is an error
    for name in ("seed0", "seed1"):
        (tmp_path / "twins" / name).mkdir(parents=True)
        (tmp_path / "twins" / name / "summary.json").write_text((runs[0] / "summary.json").read_text())
    twin = collect_rows([tmp_path / "twins"])
    assert [r.label for r in twin] == ["random-init tiny [seed0]", "random-init tiny [seed1]"]
    with pytest.raises(ValueError, match="all labelled 'X'"):
        collect_rows([runs[0], runs[1]], labels=["X", "X"])
    with pytest.raises(ValueError, match="give one per folder"):
        collect_rows([runs[0], runs[1]], labels=["X"])


def test_errors_name_the_path(runs, tmp_path):
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=f"{empty}: no summary.json"):
        main([str(empty)])
    with pytest.raises(FileNotFoundError, match="no such folder"):
        collect_rows([tmp_path / "missing"])
    bad = tmp_path / "bad" / "summary.json"
    bad.parent.mkdir()
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=f"{bad}: not valid JSON"):
        load_summary(bad)
    bad.write_text(json.dumps({"overall": {"depth": {}}}))
    with pytest.raises(ValueError, match=f"{bad}: not an evaluation summary: expected an object 'sequences'"):
        main([str(bad.parent)])
    s = json.loads((runs[0] / "summary.json").read_text())
    del s["overall"]["depth"]["released"]["rmse"]
    bad.write_text(json.dumps(s))
    with pytest.raises(ValueError, match=r"overall\.depth\.released\.rmse"):
        load_summary(bad)
    s = json.loads((runs[0] / "summary.json").read_text())
    s["overall"]["pose"]["ate"] = "0.1"
    bad.write_text(json.dumps(s))
    with pytest.raises(ValueError, match=r"overall\.pose\.ate"):
        load_summary(bad)


def test_summary_numbers_are_finite(runs):
    # the table test above compares printed numbers; make sure they are real numbers, not all '-'
    s = load_summary(runs[0] / "summary.json")
    assert all(math.isfinite(s["overall"]["depth"]["released"][k]) for k, _, _ in DEPTH)
    assert all(math.isfinite(s["overall"]["pose"][k]) for k, _, _ in POSE)


def test_depth_coverage_is_carried_into_the_tables(runs, tmp_path):
    s = json.loads((runs[0] / "summary.json").read_text())
    assert 0.0 < s["overall"]["depth"]["released"]["coverage"] <= 1.0
    s["overall"]["depth"]["released"]["coverage"] = 0.375  # e.g. predictions NaN outside the estimated field of view
    path = tmp_path / "partial" / "summary.json"
    path.parent.mkdir()
    path.write_text(json.dumps(s))
    rows = collect_rows([path.parent], protocol="released")
    assert rows[0].depth_coverage == 0.375
    text = main([str(path.parent)])
    assert "| 37.5% |" in text
    record = next(csv.DictReader(io.StringIO(csv_report(rows))))
    assert float(record["depth_coverage"]) == 0.375


def test_the_pose_heading_names_the_runs_snippet_length(tmp_path):
    def row(label: str, length: int | None) -> ReportRow:
        values = {"ate": 1.0, "rpe_rot_deg": 0.1, "rpe_trans": 0.2}
        return ReportRow(label, "scared", tmp_path / f"{label}.json", values=values, snippet_length=length)

    def heading(rows) -> str:
        return next(x for x in markdown_report(rows, ate="snippet").splitlines() if x.startswith("### Pose"))

    assert heading([row("a", None)]).startswith("### Pose (5-frame snippet ATE (mean)")  # the published length
    assert heading([row("a", 3), row("b", 3)]).startswith("### Pose (3-frame snippet ATE (mean)")
    assert "snippet (lengths differ between runs: 3, 5 frames) ATE" in heading([row("a", 3), row("b", 5)])
    assert "Sim(3)-aligned trajectory ATE RMSE" in markdown_report([row("a", 3)], ate="full")


def test_runs_that_scored_different_frames_are_noted_as_not_comparable(runs, tmp_path):
    # the two session runs scored the same 4 frames of the same clip: no note
    assert "Not comparable as is" not in main([str(runs[0]), str(runs[1])])
    # a copy of the second run as if evaluated with max_frames=3 (fewer depth frames and poses)
    fewer = tmp_path / "fewer"
    fewer.mkdir()
    summary = json.loads((runs[1] / "summary.json").read_text())
    summary["overall"]["depth"]["released"]["frames"] = 3
    summary["overall"]["pose"]["frames"] = 3
    (fewer / "summary.json").write_text(json.dumps(summary))
    text = main([str(runs[0]), str(fewer)])
    (note,) = [line for line in text.splitlines() if line.startswith("Not comparable as is")]
    assert "the synthetic runs scored different frames" in note and "depth frames, poses" in note
