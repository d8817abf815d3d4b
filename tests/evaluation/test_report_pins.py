"""Pins of `endo3r.evaluation.report` on hand-written summaries: which files are read, which summaries are refused,
which numbers and notes reach which row of the tables, and how odd values print."""

from __future__ import annotations

import csv
import io
import json
import math
import re

import pytest
from test_evaluation_report import _number, _tables

from endo3r.evaluation.report import collect_rows, csv_report, find_summaries, load_summary, main, markdown_report


def _summary(dataset: str = "scared", label: str = "m", scale: float = 1.0, **extra) -> dict:
    """A minimal valid summary.json: depth under 'released', pose, and FPS with and without flow; the depth and
    pose numbers are multiples of `scale` so two runs differ in a known way."""
    depth = {"abs_rel": 0.1 * scale, "sq_rel": 0.2 * scale, "rmse": 3.0 * scale, "rmse_log": 0.4 * scale,
             "delta1": 0.9 / scale, "delta2": 0.95, "delta3": 0.99, "frames": 10}  # fmt: skip
    pose = {"ate": 1.0 * scale, "snippet_ate": 0.5 * scale, "rpe_trans": 0.2 * scale, "rpe_rot_deg": 0.1 * scale,
            "frames": 10}  # fmt: skip
    summary = {
        "overall": {"depth": {"released": depth}, "pose": pose},
        "sequences": {"s1": {}},
        "config": {"dataset": dataset, "label": label},
        "fps": {"flow": "dis", "with_flow": {"fps": 10.0 / scale}, "without_flow": {"fps": 20.0 / scale}},
        "device": "cpu",
    }
    summary.update(extra)
    return summary


def _write(folder, summary: dict):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "summary.json").write_text(json.dumps(summary))
    return folder


def _depth_table(text: str) -> list[list[str]]:
    return next(v for k, v in _tables(text).items() if k.startswith("Depth"))


# ---- which files ---------------------------------------------------------------------------------------------------


def test_an_evaluation_folder_is_its_own_summary_not_those_below_it(tmp_path):
    """An out= folder's summary.json is the run; summaries further down (e.g. a copy of another run kept inside it)
    are not rows of their own."""
    run = _write(tmp_path / "run", _summary())
    _write(run / "older", _summary(label="older"))
    assert find_summaries(run) == [run / "summary.json"]
    assert find_summaries(tmp_path) == [run / "older" / "summary.json", run / "summary.json"]  # a parent: all


def test_a_file_other_than_summary_json_is_refused_as_not_a_folder(tmp_path):
    other = tmp_path / "results.json"
    other.write_text(json.dumps(_summary()))  # even a valid summary under another name: not what was asked for
    with pytest.raises(FileNotFoundError, match=r"results\.json: is a file, expected an evaluation output folder"):
        find_summaries(other)
    assert find_summaries(_write(tmp_path / "run", _summary()) / "summary.json") == [tmp_path / "run/summary.json"]


# ---- which summaries -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("where", "value", "needle"),
    [
        (("overall", "depth", "released", "rmse"), True, r"overall\.depth\.released\.rmse"),  # a bool is no number
        (("overall", "depth", "released", "abs_rel"), "0.1", r"overall\.depth\.released\.abs_rel"),
        (("fps", "with_flow", "fps"), "fast", r"fps\.with_flow\.fps"),
        (("config",), "scared", r"'config' to be an object"),
        (("evaluated_frames",), [1, 2], r"'evaluated_frames' to be an object"),
        (("overall", "depth", "released", "ci95"), {"n": "4", "metrics": {}}, r"overall\.depth\.released\.ci95\.n"),
        # the pose interval's sample records (the report reads their 'n'): not a traceback of the report
        (("overall", "pose", "ci95"), {"n": None, "metrics": {}, "samples": [1, 2]}, r"ci95\.samples' to be an object"),
        (("overall", "pose", "ci95"), {"n": None, "metrics": {}, "samples": {"rpe_trans": 10}}, r"samples\.rpe_trans"),
        (("overall", "pose", "ci95"), {"n": None, "metrics": {}, "samples": {"rpe_trans": {"n": "9"}}}, r"'n'"),
    ],
)
def test_a_summary_with_a_value_of_the_wrong_type_is_refused_by_name(tmp_path, where, value, needle):
    summary = _summary()
    node = summary
    for key in where[:-1]:
        node = node[key]
    node[where[-1]] = value
    path = _write(tmp_path, summary) / "summary.json"
    with pytest.raises(ValueError, match=rf"{path}: not an evaluation summary: expected .*{needle}"):
        load_summary(path)


def test_null_and_non_finite_metrics_load_and_print_as_missing(tmp_path):
    """A metric the run could not compute (null, or NaN in the JSON) prints "-" and takes no part in the bold,
    which goes to the best of the numbers there are; a NaN half-width adds no "± nan"."""
    bad = _summary(label="bad")
    bad["overall"]["depth"]["released"]["rmse_log"] = None
    bad["overall"]["depth"]["released"]["rmse"] = math.nan
    bad["overall"]["depth"]["released"]["ci95"] = {"n": 10, "metrics": {"abs_rel": {"half_width": math.nan}}}
    runs = [_write(tmp_path / "bad", bad)]
    runs += [_write(tmp_path / name, _summary(label=name, scale=k)) for name, k in (("good", 2.0), ("best", 1.5))]
    rows = collect_rows(runs)
    depth = _depth_table(markdown_report(rows))
    assert [r[1] for r in depth] == ["bad", "good", "best"]
    assert depth[0][4:6] == ["-", "-"]  # RMSE, RMSE log
    assert depth[0][2] == "**0.100**"  # AbsRel: no "± nan"
    assert [r[4] for r in depth[1:]] == ["6.000", "**4.500**"] and [r[5] for r in depth[1:]] == ["0.800", "**0.600**"]
    assert next(csv.DictReader(io.StringIO(csv_report(rows))))["rmse_log"] == ""


def test_an_unknown_ate_and_a_snippet_ate_the_summary_lacks_are_named(tmp_path):
    from endo3r.evaluation.report import summary_row

    summary = _summary()
    with pytest.raises(ValueError, match=r"ate='sim3': expected one of \['full', 'snippet'\]"):
        summary_row(summary, tmp_path / "summary.json", ate="sim3")
    del summary["overall"]["pose"]["snippet_ate"]  # a summary from before the snippet ATE
    run = _write(tmp_path, summary)
    with pytest.raises(ValueError, match=r"expected 'overall\.pose\.snippet_ate' for --ate snippet"):
        collect_rows([run], ate="snippet")
    assert collect_rows([run])[0].values["ate"] == 1.0  # the full ATE is still there


# ---- which numbers, which rows -------------------------------------------------------------------------------------


def test_bold_is_the_best_within_each_dataset(tmp_path):
    """Rows are compared with the other methods on their dataset only, never across datasets."""
    dirs = [
        _write(tmp_path / "a1", _summary("scared", "A", scale=1.0)),
        _write(tmp_path / "b1", _summary("scared", "B", scale=2.0)),
        _write(tmp_path / "a2", _summary("hamlyn", "A", scale=4.0)),
        _write(tmp_path / "b2", _summary("hamlyn", "B", scale=3.0)),
    ]
    depth = _depth_table(main([str(d) for d in dirs]))
    assert [r[:2] for r in depth] == [["scared", "A"], ["scared", "B"], ["hamlyn", "A"], ["hamlyn", "B"]]
    assert [_number(r[2]) for r in depth] == [(0.1, True), (0.2, False), (0.4, False), (0.3, True)]


def test_one_label_per_run_folder_names_every_summary_under_it(tmp_path):
    """--label k names all the summaries found under the k-th RUN_DIR (here two datasets in one folder), and the
    same label on two datasets is no clash."""
    both = tmp_path / "mine"
    _write(both / "scared", _summary("scared", "x"))
    _write(both / "hamlyn", _summary("hamlyn", "y"))
    theirs = _write(tmp_path / "theirs", _summary("scared", "z"))
    rows = collect_rows([both, theirs], labels=["Ours", "Theirs"])
    assert [(r.dataset, r.label) for r in rows] == [("hamlyn", "Ours"), ("scared", "Ours"), ("scared", "Theirs")]


def test_a_failed_run_is_marked_and_explained(tmp_path):
    summary = _summary(failed={"s2": "truncated file"}, pose_failed={"s3": "non-finite T_wc"})
    text = main([str(_write(tmp_path, summary))])
    assert _depth_table(text)[0][1] == "m †"
    assert "† some sequences of that run failed" in text and "| s2, s3 |" in text
    record = next(csv.DictReader(io.StringIO(csv_report(collect_rows([tmp_path])))))
    assert record["failed_sequences"] == "s2 s3"


def test_a_gt_camera_that_never_moves_is_listed_not_daggered(tmp_path):
    """A sequence under 'pose_gt_failed' (the data's failure, every method gets it; its depth is scored) gave its
    row a † and the footnote "its numbers cover the others only"."""
    summary = _summary(pose_gt_failed={"s2": "the ground-truth camera centre never moves"})
    text = main([str(_write(tmp_path, summary))])
    assert _depth_table(text)[0][1] == "m" and "†" not in text
    assert "| s2 (GT camera never moves) |" in text and "(GT camera never moves): that sequence's" in text
    (row,) = collect_rows([tmp_path])
    assert row.failed == [] and row.gt_still == ["s2"]
    record = next(csv.DictReader(io.StringIO(csv_report([row]))))
    assert record["failed_sequences"] == "" and record["gt_still_sequences"] == "s2"
    # with a failure of the method's own beside it: the † and the list of both
    text = main([str(_write(tmp_path, {**summary, "failed": {"s3": "truncated file"}}))])
    assert _depth_table(text)[0][1] == "m †" and "| s3, s2 (GT camera never moves) |" in text


def test_labels_with_a_pipe_stay_in_their_cell(tmp_path):
    text = main([str(_write(tmp_path, _summary(label="ours | v2")))])
    row = next(line for line in text.splitlines() if line.startswith("| scared | ours"))
    assert row.startswith("| scared | ours \\| v2 | 0.100 |")
    assert len(re.findall(r"(?<!\\)\|", row)) == 9  # the borders of dataset, method and six numbers: no extra cell


def test_fps_without_flow_names_no_flow_and_the_device_is_the_cards_name(tmp_path):
    """The flow backend is a note of the with-flow FPS only; the table names the GPU, not just "cuda"."""
    run = _write(tmp_path, _summary(device="cuda", device_name="NVIDIA H100"))
    (row,) = collect_rows([run], fps="without_flow")
    assert (row.values["fps"], row.fps_kind, row.flow, row.device) == (20.0, "without_flow", None, "NVIDIA H100")
    text = markdown_report([row])
    assert "| without flow | NVIDIA H100 |" in text
    (auto,) = collect_rows([run])
    assert (auto.values["fps"], auto.flow) == (10.0, "dis") and "| with flow (dis) |" in markdown_report([auto])


def test_pose_frames_coverage_and_snippet_length_come_from_the_summary(tmp_path):
    """A zero coverage is a number (0.0%), not missing; the pose count and the run's snippet length are carried."""
    summary = _summary()
    summary["overall"]["depth"]["released"]["coverage"] = 0.0
    summary["overall"]["pose"]["frames"] = 7
    summary["config"]["snippet_length"] = 3
    (row,) = collect_rows([_write(tmp_path, summary)], ate="snippet")
    assert (row.depth_coverage, row.pose_frames, row.snippet_length) == (0.0, 7, 3)
    text = markdown_report([row], ate="snippet")
    assert "### Pose (3-frame snippet ATE (mean)" in text and "| m | 10 | 0.0% | 7 |" in text
    record = next(csv.DictReader(io.StringIO(csv_report([row]))))
    assert (record["depth_coverage"], record["pose_frames"]) == ("0.0", "7")


def test_the_snippet_heading_ignores_runs_without_poses(tmp_path):
    """Only the runs in the pose table decide its heading: a depth-only dataset's snippet length is not in it."""
    depth_only = _summary("hamlyn", "d")
    depth_only["overall"]["pose"] = None
    depth_only["config"]["snippet_length"] = 3
    rows = collect_rows([_write(tmp_path / "p", _summary()), _write(tmp_path / "d", depth_only)], ate="snippet")
    text = markdown_report(rows, ate="snippet")
    assert "### Pose (5-frame snippet ATE (mean)" in text
    pose = next(v for k, v in _tables(text).items() if k.startswith("Pose"))
    assert [r[0] for r in pose] == ["scared"]  # the depth-only dataset has no pose rows
