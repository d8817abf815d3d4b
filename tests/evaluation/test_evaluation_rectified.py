"""Evaluation on the prepared `rectify` frames: a tiny raw (distorted, rotated) synthetic rig through the real stage."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endo3r.backends.h5io import FramesH5, write_frames_h5
from endo3r.backends.rectify import DEPTH_NEAREST, crop_resize
from endo3r.data.schema import DataError
from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from endo3r.evaluation.evaluate import (
    EvalConfig,
    SequencePrediction,
    evaluate_sequences,
    main,
    open_eval_dataset,
    open_eval_sequences,
    resolve_frame_source,
)
from endo3r.evaluation.rectified import RectifiedSequence, locate_rectified, open_rectified
from endo3r.paths import configs_dir
from pipeline import RunOptions, compose, prepare
from tests._hints import clone_folder

W, H, FRAMES = 80, 64, 4
SEQ = "sequence_0000"

CONFIGS_DIR = configs_dir()


def prep_overrides(raw) -> list[str]:
    """What `make prepare-data` is given here (beyond mix= and cache_root=): the synthetic set, shrunk."""
    return [
        f"datasets.synthetic.source.root={raw}",
        "datasets.synthetic.source.generate=null",  # the root holds this test's own clip: nothing to render
        f"stages.rectify.params.width={W}",
        f"stages.rectify.params.height={H}",
    ]


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw_rig")
    clip = generate(
        SyntheticConfig(num_frames=FRAMES, width=W, height=H, texture_face_px=32, vessel_trees=4, seed=0, rig="raw")
    )
    assert not clip.rectified  # distortion and a rotated right camera: rectification really moves pixels
    save_npz(clip, root / f"{SEQ}.npz")
    return root


@pytest.fixture(scope="module")
def cache(raw, tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    cfg = compose(CONFIGS_DIR, ["mix=synthetic", f"cache_root={cache}", *prep_overrides(raw)])
    result = prepare(cfg, RunOptions(only=["rectify"]))
    assert result.ok, [(o.stage, o.state, o.failed) for o in result.outcomes]
    return cache


def eval_cfg(raw, cache, **kw) -> EvalConfig:
    return EvalConfig(
        dataset="synthetic", cache_root=str(cache), prepare_overrides=prep_overrides(raw), sequences=[], **kw
    )


class _RectifiedOracle:
    """Predicts the rectified GT depth x 2.5 (cropped like the model input) and a Sim(3)-moved rectified T_wc."""

    size_hw = (48, 64)  # another aspect than 64 x 80: the GT crop must follow the prediction's

    def __init__(self, h5_path):
        with FramesH5(h5_path) as f:
            self.depth, self.T_wc = f.read("depth_gt"), f.read("T_wc")

    def __call__(self, images):
        n = sum(1 for _ in images)
        depth = np.stack([crop_resize(d, self.size_hw, DEPTH_NEAREST) * 2.5 for d in self.depth[:n]])
        T = self.T_wc[:n].copy()
        R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
        T[:, :3, :3] = R @ T[:, :3, :3]
        T[:, :3, 3] = 0.2 * T[:, :3, 3] @ R.T - 4.0
        return SequencePrediction(depth=depth, T_wc=T)


def test_default_frame_source_follows_the_dataset_config():
    assert resolve_frame_source("synthetic", None) == "rectified"  # a mix prepares it with the rectify stage
    assert resolve_frame_source("hamlyn", None) == "raw"  # in no mix: nothing rectified to read
    assert resolve_frame_source("synthetic", "raw") == "raw"
    with pytest.raises(ValueError, match="frame_source='rectify'"):
        resolve_frame_source("synthetic", "rectify")


def test_rectified_oracle_scores_zero_and_raw_frames_differ(raw, cache):
    seqs, evaluated = open_eval_sequences(eval_cfg(raw, cache, frame_source="rectified"))
    assert evaluated["source"] == "rectified" and evaluated["working_size_hw"] == [H, W]
    h5 = cache / "synthetic" / "rectify" / evaluated["key16"] / SEQ / "rectify.h5"
    assert seqs[0].path == h5 and evaluated["cache_folder"] == str(h5.parent.parent)
    oracle = _RectifiedOracle(h5)
    report = evaluate_sequences(seqs, oracle, "all", dataset="synthetic")
    # per_frame_median scores at the GT's grid (H x W): the 4:3 oracle covers its centre columns only and its
    # upsampled disparity is not exact there (exactness at the GT's grid: test_evaluation_endodac.py)
    endodac = report["overall"]["depth"].pop("per_frame_median")
    assert endodac["frames"] == FRAMES and 0.0 < endodac["abs_rel"] < 0.05 and endodac["coverage"] < 1.0
    for proto, overall in report["overall"]["depth"].items():
        assert overall["frames"] == FRAMES, proto
        assert overall["abs_rel"] == pytest.approx(0.0, abs=1e-6), proto
        assert overall["delta1"] == 1.0, proto
    pose = report["overall"]["pose"]  # the re-based rectified T_wc, moved by a Sim(3): alignment undoes it
    assert pose["ate"] < 1e-6 and pose["rpe_trans"] < 1e-6 and pose["rpe_rot_deg"] < 1e-4
    assert report["sequences"][SEQ]["input_hw"] == [H, W]

    # The same prediction scored against the raw (distorted, unrectified) frames' GT is simply another task:
    # its depth pixels do not correspond, so it is far from the rectified score.
    raw_seqs = open_eval_dataset("synthetic", str(raw))
    raw_report = evaluate_sequences(raw_seqs, oracle, "released", dataset="synthetic")
    assert raw_report["sequences"][SEQ]["input_hw"] == [H, W]  # the raw frames happen to share the size here
    assert raw_report["overall"]["depth"]["released"]["abs_rel"] > 1e-3
    # Rectification only turns the camera about its centre: the camera centres of the raw GT trajectory are a rigid
    # motion of the rectified ones (ATE still ~0), but relative rotations are expressed in a camera frame turned by
    # R1, so the rotational RPE against the raw GT is not zero.
    assert raw_report["overall"]["pose"]["ate"] < 1e-6
    assert raw_report["overall"]["pose"]["rpe_rot_deg"] > 1e-4


def test_rectified_frames_match_the_stage_output(raw, cache):
    rc = locate_rectified("synthetic", CONFIGS_DIR, cache_root=str(cache), overrides=prep_overrides(raw))
    assert rc.mix == "synthetic" and rc.units == [SEQ] and rc.size_hw == (H, W)
    (seq,) = open_rectified(rc)
    frames = list(seq.frames())
    assert len(frames) == len(seq) == FRAMES
    with FramesH5(seq.path) as f:
        np.testing.assert_array_equal(frames[2].image, f.read("left", 2))
        np.testing.assert_allclose(frames[0].T_wc, np.eye(4), atol=1e-9)  # re-based on the rectified frame 0
        np.testing.assert_allclose(frames[3].T_wc, f.read("T_wc", 3))
        np.testing.assert_allclose(frames[1].K, f.attrs["K"])
    assert frames[1].image.shape == (H, W, 3) and frames[1].depth_gt.shape == (H, W)
    assert (frames[1].depth_gt > 0).mean() > 0.5
    with pytest.raises(ValueError, match="not in the rectified output"):
        open_rectified(rc, ["sequence_0042"])


def test_rectified_frames_are_found_without_the_later_stages_weights(raw, cache, tmp_path):
    # scoring reads rectify's output only: Depth Anything weights not downloaded yet must not stop it
    missing = [
        "stages.video_depth.params.backend=depth_anything_v2",
        f"stages.video_depth.params.depth_anything_v2.model={tmp_path / 'no_such_model'}",
    ]
    rc = locate_rectified("synthetic", CONFIGS_DIR, cache_root=str(cache), overrides=[*prep_overrides(raw), *missing])
    assert rc.units == [SEQ]


def test_valid_area_and_bad_depth_are_masked(tmp_path):
    depth = np.full((2, 8, 10), 40.0, np.float32)
    depth[1, 0, 0], depth[1, 0, 1] = np.nan, -3.0
    valid = np.ones((1, 8, 10), bool)
    valid[0, :, :2] = False  # left border outside the raw image
    write_frames_h5(
        tmp_path / "u" / "rectify.h5",
        {
            "left": np.zeros((2, 8, 10, 3), np.uint8),
            "depth_gt": depth,
            "T_wc": np.stack([np.eye(4)] * 2),
            "valid_area": valid,
        },
        dtypes={"depth_gt": "float32", "T_wc": "float64"},
    )
    frames = list(RectifiedSequence("x", "u", tmp_path / "u").frames())
    assert frames[0].timestamp is None and frames[0].K is None
    for f in frames:
        assert (f.depth_gt[:, :2] == 0).all() and (f.depth_gt[1:, 2:] == 40.0).all()
    assert frames[1].depth_gt[0, 2] == 40.0 and np.isfinite(frames[1].depth_gt).all()

    write_frames_h5(tmp_path / "m" / "rectify.h5", {"left": np.zeros((3, 8, 10, 3), np.uint8)})  # monocular, no GT
    mono = RectifiedSequence("x", "m", tmp_path / "m")
    assert len(mono) == 3 and all(f.depth_gt is None and f.T_wc is None for f in mono.frames())

    write_frames_h5(tmp_path / "v" / "rectify.h5", {"left": np.zeros((2, 8, 10, 3), np.uint8), "T_wc": np.eye(4)[None]})
    with pytest.raises(DataError, match="'T_wc' has 1 frames, 'left' has 2"):
        RectifiedSequence("x", "v", tmp_path / "v")
    with pytest.raises(DataError, match="missing"):
        RectifiedSequence("x", "w", tmp_path / "w")


def test_missing_cache_names_the_prepare_command(raw, cache, tmp_path, monkeypatch):
    monkeypatch.chdir(clone_folder(tmp_path, own_venv=True))  # hints in a clone's make form: the form under test
    empty = tmp_path / "empty_cache"
    with pytest.raises(FileNotFoundError) as err:
        open_eval_sequences(eval_cfg(raw, empty))
    msg = str(err.value)
    assert "make prepare-data MIX=synthetic ARGS='--only rectify --datasets synthetic" in msg
    assert f"cache_root={empty}" in msg
    assert f"stages.rectify.params.width={W}" in msg and "is missing at" in msg and "frame_source=raw" in msg
    # Another working size is another key: the prepared 80 x 64 output must not stand in for it.
    other = [*prep_overrides(raw), "stages.rectify.params.width=96"]
    with pytest.raises(FileNotFoundError, match=r"is stale.* at .*stages\.rectify\.params\.width=96"):
        locate_rectified("synthetic", CONFIGS_DIR, cache_root=str(cache), overrides=other)
    with pytest.raises(ValueError, match="does not list dataset"):
        locate_rectified("scared", CONFIGS_DIR, mix="synthetic")
    with pytest.raises(ValueError, match="no mix .* lists it.*frame_source=raw"):
        locate_rectified("hamlyn", CONFIGS_DIR)
    # Without any prepare overrides the message reminds that a cache prepared with some has other keys.
    with pytest.raises(FileNotFoundError) as err:
        locate_rectified("synthetic", CONFIGS_DIR, cache_root=str(empty), root=str(tmp_path / "none"))
    msg = str(err.value)
    assert msg.count("dataset 'synthetic':") == 1 and "raw folder" in msg
    assert "pass the same ones as prepare_overrides=[k=v,...]" in msg


def test_partial_cache_is_reported(raw, cache, tmp_path):
    import shutil

    rc = locate_rectified("synthetic", CONFIGS_DIR, cache_root=str(cache), overrides=prep_overrides(raw))
    copy = tmp_path / "cache"
    shutil.copytree(cache, copy)
    moved = copy / "synthetic" / "rectify" / rc.key[:16]
    (moved / SEQ / "rectify.h5").write_bytes(b"truncated")  # size no longer matches its record
    with pytest.raises(FileNotFoundError, match=r"partial 0/1 \(damaged: sequence_0000\).*--only rectify"):
        locate_rectified("synthetic", CONFIGS_DIR, cache_root=str(copy), overrides=prep_overrides(raw))


def test_cli_tiny_random_model_on_rectified_frames(raw, cache, tmp_path):
    out = tmp_path / "eval"
    listed = "[" + ",".join(prep_overrides(raw)) + "]"
    main(
        [
            "dataset=synthetic",
            "frame_source=rectified",
            f"cache_root={cache}",
            f"prepare_overrides={listed}",
            "random_init=true",
            "model=tiny",
            "flow=null",
            f"out={out}",
            "max_frames=3",
        ]
    )
    summary = json.loads((out / "summary.json").read_text())
    ev = summary["evaluated_frames"]
    assert ev["source"] == "rectified" and ev["mix"] == "synthetic" and ev["working_size_hw"] == [H, W]
    assert (cache / "synthetic" / "rectify" / ev["key16"]).is_dir() and len(ev["prediction_size_hw"]) == 2
    assert (out / "results.md").read_text().startswith(f"Frames: rectified ({ev['cache_folder']})")
    seq = summary["sequences"][SEQ]
    assert seq["frames"] == 3 and seq["input_hw"] == [H, W]
    assert summary["overall"]["depth"]["released"]["frames"] == 3
    assert summary["overall"]["depth"]["released"]["abs_rel"] is not None and seq["pose"]["ate"] is not None


def _training_run(base, cache_root, overrides) -> str:
    """A run folder as `endo3r.training.train` leaves it: config.yaml and a tiny checkpoint; returns its ckpt."""
    import dataclasses

    import torch

    from endo3r.model.config import load_model_config
    from endo3r.model.endo3r import Endo3R
    from endo3r.training.data import DataConfig
    from endo3r.training.train import TrainConfig, save_config

    run_dir = base / "runs" / "synthetic" / "debug"
    cfg = TrainConfig(mix="synthetic", exp="debug", model="tiny", run_dir=str(run_dir), cache_root=str(cache_root))
    cfg.data = DataConfig(prepare_overrides=list(overrides))
    save_config(run_dir, {**dataclasses.asdict(cfg), "model_config": load_model_config("tiny").to_dict()}, False)
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    ckpt.parent.mkdir(parents=True)
    torch.manual_seed(0)
    torch.save({"model": Endo3R(load_model_config("tiny")).state_dict()}, ckpt)
    return str(ckpt)


def test_eval_of_a_run_checkpoint_takes_the_runs_prepare_overrides(raw, cache, tmp_path, caplog):
    import logging

    from endo3r.evaluation.evaluate import apply_run_defaults

    ckpt = _training_run(tmp_path, cache, prep_overrides(raw))
    out = tmp_path / "eval"
    with caplog.at_level(logging.INFO, logger="endo3r.evaluation.evaluate"):
        main(["dataset=synthetic", f"ckpt={ckpt}", "model=tiny", "flow=null", f"out={out}", "max_frames=2"])
    assert any("lies in a training run folder" in r.getMessage() for r in caplog.records)
    summary = json.loads((out / "summary.json").read_text())
    ev = summary["evaluated_frames"]
    assert ev["source"] == "rectified" and ev["working_size_hw"] == [H, W] and ev["mix"] == "synthetic"
    assert ev["prepare_overrides"] == [f"cache_root={cache}", *prep_overrides(raw)]
    assert ev["options_from_run"]["keys"]["prepare_overrides"] == prep_overrides(raw)
    assert ev["options_from_run"]["config"].endswith("runs/synthetic/debug/config.yaml")
    assert summary["sequences"][SEQ]["frames"] == 2

    base = EvalConfig(dataset="synthetic", ckpt=ckpt)
    # what the user passes wins; a root= drops the run's raw root from the overrides it takes
    mine, taken = apply_run_defaults(EvalConfig(dataset="synthetic", ckpt=ckpt, prepare_overrides=["a.b=1"]))
    assert mine.prepare_overrides == ["a.b=1"] and "prepare_overrides" not in taken["keys"]
    rooted, _ = apply_run_defaults(EvalConfig(dataset="synthetic", ckpt=ckpt, root=str(raw)))
    assert rooted.prepare_overrides == prep_overrides(raw)[1:]
    # nothing is taken for raw frames or for a checkpoint outside a run folder
    assert apply_run_defaults(EvalConfig(dataset="synthetic", ckpt=ckpt, frame_source="raw"))[1] == {}
    loose = tmp_path / "loose.ckpt"
    loose.write_bytes(b"")
    assert apply_run_defaults(EvalConfig(dataset="synthetic", ckpt=str(loose))) == (
        EvalConfig(dataset="synthetic", ckpt=str(loose)),
        {},
    )
    assert apply_run_defaults(base)[0].cache_root == str(cache)
    (tmp_path / "runs" / "synthetic" / "debug" / "config.yaml").write_text("data: {prepare_overrides: 3}\n")
    with pytest.raises(ValueError, match=r"config.yaml: data.prepare_overrides must be a list"):
        apply_run_defaults(base)


def test_a_missing_cache_names_its_prepare_command_before_the_model_loads(
    raw, tmp_path, tmp_path_factory, no_model, monkeypatch
):
    # the command used to come only after the checkpoint was read (minutes for a ViT-L one)
    monkeypatch.chdir(clone_folder(tmp_path_factory.mktemp("here"), own_venv=True))  # the make form under test
    overrides = ",".join(prep_overrides(raw))
    argv = ["dataset=synthetic", f"cache_root={tmp_path}", f"prepare_overrides=[{overrides}]", "random_init=true"]
    with pytest.raises(
        FileNotFoundError, match=rf"is missing at .*make prepare-data MIX=synthetic .*cache_root={tmp_path}"
    ):
        main([*argv, "model=tiny", f"out={tmp_path / 'ev'}"])
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_eval_errors_of_a_run_checkpoint_name_the_runs_prepare_command(raw, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(clone_folder(tmp_path, own_venv=True))  # hints in a clone's make form: the form under test
    from endo3r.evaluation.evaluate import apply_run_defaults, cli

    empty = tmp_path / "empty_cache"
    ckpt = _training_run(tmp_path / "a", empty, prep_overrides(raw))
    with pytest.raises(FileNotFoundError) as err:
        open_eval_sequences(apply_run_defaults(EvalConfig(dataset="synthetic", ckpt=ckpt))[0])
    msg = str(err.value)
    assert "is missing at" in msg and f"cache_root={empty}" in msg
    assert f"datasets.synthetic.source.root={raw} datasets.synthetic.source.generate=null" in msg
    assert "pass the same ones as prepare_overrides" not in msg  # the overrides are there: no reminder

    # a missing raw folder: one clean line, the dataset named once, the command with the run's overrides
    gone = tmp_path / "gone"
    ckpt = _training_run(tmp_path / "b", empty, [f"datasets.synthetic.source.root={gone}", *prep_overrides(raw)[1:]])
    assert cli(["dataset=synthetic", f"ckpt={ckpt}", "model=tiny", "flow=null", f"out={tmp_path / 'out'}"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("endo3r.evaluation.evaluate: error: dataset 'synthetic': raw folder")
    assert line.count("dataset 'synthetic':") == 1 and "Traceback" not in line
    assert f"make prepare-data MIX=synthetic ARGS='--only rectify --datasets synthetic cache_root={empty}" in line
    assert f"datasets.synthetic.source.root={gone}" in line and f"stages.rectify.params.width={W}" in line
    assert not (tmp_path / "out").exists()
