"""`python -m endo3r.evaluation.evaluate` end to end on a tiny synthetic dataset, and an oracle through the API."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endo3r.backends.rectify import DEPTH_NEAREST, crop_resize
from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from endo3r.evaluation.evaluate import SequencePrediction, evaluate_sequences, main, open_eval_dataset


@pytest.fixture(scope="module")
def raw_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic_raw")
    cfg = SyntheticConfig(num_frames=4, width=96, height=64, texture_face_px=32, vessel_trees=4, seed=3)
    save_npz(generate(cfg), root / "sequence_0003.npz")
    return root


def _finite(tree):
    if isinstance(tree, dict):
        return all(_finite(v) for v in tree.values())
    if isinstance(tree, list):
        return all(_finite(v) for v in tree)
    return not isinstance(tree, float) or math.isfinite(tree)


def test_cli_tiny_random_model_writes_finite_json(raw_root, tmp_path):
    out = tmp_path / "eval"
    main(
        [
            f"root={raw_root}",
            "dataset=synthetic",
            "frame_source=raw",
            "random_init=true",
            "model=tiny",
            f"out={out}",
            "protocol=all",
            "max_frames=4",
            "fps_frames=3",
        ]
    )
    summary = json.loads((out / "summary.json").read_text())
    seq = summary["sequences"]["sequence_0003"]
    assert seq["frames"] == 4
    for proto in ("released", "per_frame_median", "scale_shift_disparity"):
        overall = summary["overall"]["depth"][proto]
        assert overall["frames"] == 4 and all(overall[m] is not None for m in ("abs_rel", "rmse", "delta1"))
    assert summary["overall"]["pose"]["ate"] is not None
    assert _finite(summary["overall"]) and _finite(seq["depth"]) and _finite(seq["pose"])
    assert summary["fps"]["with_flow"]["fps"] > 0 and summary["fps"]["without_flow"]["fps"] > 0
    assert summary["provenance"]["torch"] and "commit" in summary["provenance"] and summary["device_name"] == "cpu"
    assert json.loads((out / "sequences" / "sequence_0003.json").read_text())["id"] == "sequence_0003"
    assert "released" in (out / "results.md").read_text()
    assert summary["evaluated_frames"] == {
        "source": "raw",
        "dataset": "synthetic",
        "root": str(raw_root),
        "prediction_size_hw": [64, 80],
    }
    assert seq["input_hw"] == [64, 96]


def test_cli_bad_options(raw_root):
    with pytest.raises(ValueError, match="no .*datasets"):
        main(["dataset=nope", "random_init=true", "model=tiny"])
    # neither ckpt= nor random_init=true: said first (check_network_options), before the data is looked up
    with pytest.raises(ValueError, match=r"ckpt=<file> is required"):
        main([f"root={raw_root / 'missing'}", "dataset=synthetic", "model=tiny"])
    with pytest.raises(ValueError, match="protocl"):
        main(["dataset=synthetic", "protocl=released"])


def test_a_missing_ckpt_file_is_named_before_the_data_lookup(raw_root, tmp_path):
    """ckpt= was first opened at the load, after the evaluation's data lookup: a misspelt path was reported as the
    data's problem (here a missing root) or only after the data's checks."""
    ckpt = tmp_path / "runs" / "lastt.ckpt"
    with pytest.raises(FileNotFoundError, match=rf"checkpoint file {re.escape(str(ckpt))} not found\. Public"):
        main([f"root={raw_root / 'missing'}", "dataset=synthetic", "model=tiny", f"ckpt={ckpt}"])
    with pytest.raises(ValueError, match="is a folder, expected a checkpoint file"):
        main([f"root={raw_root / 'missing'}", "dataset=synthetic", "model=tiny", f"ckpt={tmp_path}"])


class _Oracle:
    """Predicts GT depth x 3 (cropped like the model input) and a Sim(3)-moved GT trajectory."""

    size_hw = (48, 64)

    def __init__(self, clip_path):
        data = np.load(clip_path)
        self.depth, self.T_wc = data["depth"], data["T_wc"]

    def __call__(self, images):
        n = sum(1 for _ in images)  # the evaluation records GT while the images are consumed
        depth = np.stack([crop_resize(d, self.size_hw, DEPTH_NEAREST) * 3.0 for d in self.depth[:n]])
        T = self.T_wc[:n].copy()
        R = Rotation.from_rotvec([0.1, 0.4, -0.2]).as_matrix()
        T[:, :3, :3] = R @ T[:, :3, :3]
        T[:, :3, 3] = 0.5 * T[:, :3, 3] @ R.T + 7.0
        return SequencePrediction(depth=depth, T_wc=T)


def test_oracle_predictor_scores_zero(raw_root):
    seqs = open_eval_dataset("synthetic", str(raw_root))
    report = evaluate_sequences(seqs, _Oracle(raw_root / "sequence_0003.npz"), "all", dataset="synthetic")
    # per_frame_median scores at the GT's 64x96 grid: the 48x64 oracle saw only the centre 64x85 columns (crop to
    # 4:3), so the rest of the GT is unscored, and its upsampled disparity is no longer exact
    gt = np.load(raw_root / "sequence_0003.npz")["depth"][:4]
    valid = (gt > 1e-3) & (gt < 150.0)
    endodac = report["overall"]["depth"].pop("per_frame_median")
    assert endodac["frames"] == 4 and 0.0 < endodac["abs_rel"] < 0.05
    assert endodac["coverage"] == pytest.approx(valid[:, :, 5:90].sum() / valid.sum())
    for proto, overall in report["overall"]["depth"].items():
        assert overall["frames"] == 4, proto
        assert overall["abs_rel"] == pytest.approx(0.0, abs=1e-6), proto
        assert overall["delta1"] == 1.0
        assert overall["coverage"] == 1.0 and overall["gt_frames"] == 4  # a dense prediction scores every GT pixel
        assert report["sequences"]["sequence_0003"]["depth"][proto]["coverage"] == 1.0
    pose = report["overall"]["pose"]
    assert pose["ate"] < 1e-6 and pose["rpe_trans"] < 1e-6 and pose["snippet_ate"] < 1e-6
    with pytest.raises(ValueError, match="unknown depth protocol"):
        evaluate_sequences(seqs, _Oracle(raw_root / "sequence_0003.npz"), "median")


def test_a_broken_sequence_is_recorded_and_the_others_still_scored(raw_root, tmp_path):
    from endo3r.data.schema import BrokenSequence, DataError
    from endo3r.evaluation.report import collect_rows, markdown_report

    good = open_eval_dataset("synthetic", str(raw_root))
    bad = BrokenSequence(
        dataset="synthetic", id="sequence_0009", root=raw_root, error=DataError(f"{raw_root}/x.npz: truncated file")
    )
    oracle = _Oracle(raw_root / "sequence_0003.npz")
    report = evaluate_sequences([bad, *good], oracle, "released", dataset="synthetic")
    assert report["failed"] == {"sequence_0009": f"{raw_root}/x.npz: truncated file"}
    assert list(report["sequences"]) == ["sequence_0003"] and report["overall"]["depth"]["released"]["frames"] == 4
    with pytest.raises(DataError, match="truncated"):
        evaluate_sequences([bad, *good], oracle, "released", dataset="synthetic", strict=True)
    with pytest.raises(DataError, match="every sequence failed"):
        evaluate_sequences([bad], oracle, "released", dataset="synthetic")
    # the results table marks the run whose numbers cover fewer sequences
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text(json.dumps({**report, "config": {"dataset": "synthetic"}}))
    (row,) = collect_rows([tmp_path / "run"])
    assert row.failed == ["sequence_0009"]
    table = markdown_report([row])
    assert "†" in table and "sequence_0009" in table


def test_a_lost_camera_is_recorded_not_fatal(raw_root, tmp_path):
    """A predictor returning a non-finite T_wc fails that sequence's pose (recorded, daggered), not the whole run."""
    from endo3r.evaluation.report import collect_rows

    class _LostCamera(_Oracle):
        def __call__(self, images):
            pred = super().__call__(images)
            pred.T_wc[2, 0, 3] = np.nan
            return pred

    seqs = open_eval_dataset("synthetic", str(raw_root))
    report = evaluate_sequences(seqs, _LostCamera(raw_root / "sequence_0003.npz"), "released", dataset="synthetic")
    assert report["pose_failed"] == {"sequence_0003": "non-finite predicted T_wc at 1 frame(s): [2]"}
    assert report["overall"]["pose"] is None and report["sequences"]["sequence_0003"]["pose"] is None
    assert report["overall"]["depth"]["released"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)  # depth still scored
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text(json.dumps({**report, "config": {"dataset": "synthetic"}}))
    (row,) = collect_rows([tmp_path / "run"])
    assert row.failed == ["sequence_0003"]


def test_cli_measures_fps_on_a_sequence_that_did_not_fail(raw_root, tmp_path, capsys):
    # sequence_0001 sorts first and is broken: the FPS run must not read it and lose the finished evaluation
    root = tmp_path / "raw"
    root.mkdir()
    (root / "sequence_0003.npz").write_bytes((raw_root / "sequence_0003.npz").read_bytes())
    (root / "sequence_0001.npz").write_bytes(b"not a zip file")
    out = tmp_path / "eval"
    argv = [f"root={root}", "dataset=synthetic", "frame_source=raw", "random_init=true", "model=tiny", f"out={out}"]
    main([*argv, "max_frames=3", "fps_frames=3", "flow=null"])
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["failed"]) == ["sequence_0001"] and list(summary["sequences"]) == ["sequence_0003"]
    assert summary["fps"]["without_flow"]["fps"] > 0 and summary["fps"]["without_flow"]["frames"] == 1
    # the closing line counts what was scored, not what was asked for
    assert f"evaluation of 2 sequence(s) (1 scored, 1 failed), raw frames, written to {out}" in capsys.readouterr().out


def test_the_default_folder_is_named_by_dataset_and_weights(raw_root, tmp_path, monkeypatch):
    from endo3r.evaluation.evaluate import EvalConfig, default_out

    # evaluations of other weights land side by side under outputs/eval/ (one `report outputs/eval/*`)
    assert default_out(EvalConfig(dataset="scared_test", ckpt="runs/hybrid/base/checkpoints/last.ckpt")) == (
        Path("outputs/eval/scared_test_base")
    )
    assert default_out(EvalConfig(dataset="hamlyn", ckpt="w/endo3r.pth", label="w/ L_dep")) == Path(
        "outputs/eval/hamlyn_w_L_dep"
    )
    monkeypatch.chdir(tmp_path)
    args = [f"root={raw_root}", "dataset=synthetic", "frame_source=raw", "model=tiny", "max_frames=3"]
    main([*args, "random_init=true"])
    assert json.loads((tmp_path / "outputs/eval/synthetic_random-init/summary.json").read_text())["weights"] == "random"


def test_a_rerun_into_the_same_folder_replaces_the_previous_evaluation_whole(raw_root, tmp_path):
    out = tmp_path / "eval"
    (out / "sequences").mkdir(parents=True)
    # a previous evaluation of another sequence, and the user's notes beside it
    (out / "sequences" / "sequence_0009.json").write_text("{}")
    (out / "summary.json").write_text("{}")
    (out / "notes.md").write_text("mine")
    args = [f"root={raw_root}", "dataset=synthetic", "frame_source=raw", "random_init=true", "model=tiny"]
    main([*args, "max_frames=3", f"out={out}"])
    assert sorted(p.name for p in (out / "sequences").iterdir()) == ["sequence_0003.json"]
    assert json.loads((out / "summary.json").read_text())["sequences"]["sequence_0003"]["frames"] == 3
    assert (out / "notes.md").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval"]  # no staging folder left beside it
