"""The README's real-data workflow end to end on a synthetic SCARED release: prepare the training split, train,
prepare the evaluation split, evaluate the trained checkpoint on it: the commands a user types, through their CLIs."""

import json
import shutil
from pathlib import Path

import numpy as np

from endo3r.data.layouts import write_layout
from endo3r.data.synthetic import SyntheticConfig, generate

REPO = Path(__file__).resolve().parents[1]
STAGES = [
    "stages.rectify.params.width=80",
    "stages.rectify.params.height=64",
    "stages.stereo_depth.params.sgbm.num_disparities=16",
    "stages.pack.params.clip_len=3",
]


def test_scared_prepare_train_evaluate(tmp_path, monkeypatch):
    from endo3r.evaluation.evaluate import main as evaluate
    from endo3r.training.train import main as train
    from pipeline.cli import main as pipeline

    configs = tmp_path / "configs"
    shutil.copytree(REPO / "configs", configs)
    (configs / "mixes" / "scared_only.yaml").write_text("datasets:\n  - {name: scared, weight: 1.0}\n")
    monkeypatch.setenv("ENDO3R_RAW", str(tmp_path / "raw"))  # what both SCARED yamls read
    clip = generate(SyntheticConfig(num_frames=5, width=128, height=96, texture_face_px=64, vessel_trees=8, seed=0))
    for dataset in (1, 2, 8):  # 1 and 2 train (2 is held out for validation), 8 is the test split
        write_layout(clip, "scared", tmp_path / "raw" / "scared", index=dataset)
    cache = tmp_path / "cache"
    common = ["--configs-dir", str(configs), f"cache_root={cache}", *STAGES]

    assert pipeline(["prepare", "mix=scared_only", *common]) == 0
    assert pipeline(["prepare", "mix=eval", *common]) == 0
    units = sorted(p.name for p in (cache / "scared_test" / "rectify").glob("*/dataset*"))
    assert units == ["dataset8_keyframe1"]  # the test split only, never in the training shards
    assert not list((cache / "scared" / "pack").glob("*/dataset8*"))

    run_dir = tmp_path / "run"
    overrides = "[" + ",".join(STAGES) + "]"
    assert (
        train(
            [
                "mix=scared_only",
                "exp=wf",
                "model=tiny",
                f"configs_dir={configs}",
                f"cache_root={cache}",
                f"run_dir={run_dir}",
                f"data.prepare_overrides={overrides}",
                "data.num_workers=0",
                "data.batch_size=1",
                "data.samples_per_epoch=4",
                "trainer.max_steps=2",
                "trainer.accelerator=cpu",
                "trainer.devices=1",
                "trainer.val_check_interval=2",
                "trainer.enable_progress_bar=false",
            ]
        )
        == 0
    )
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()

    out = tmp_path / "eval"
    report = evaluate(
        [
            "dataset=scared_test",
            f"ckpt={ckpt}",
            f"configs_dir={configs}",
            f"cache_root={cache}",
            f"prepare_overrides={overrides}",
            f"out={out}",
            "protocol=all",
            "flow=null",
            "pnp={backend: opencv, max_points: 200, ransac_iters: 20}",
        ]
    )
    assert report["evaluated_frames"]["source"] == "rectified" and list(report["sequences"]) == ["dataset8_keyframe1"]
    summary = json.loads((out / "summary.json").read_text())
    for protocol in ("released", "per_frame_median", "scale_shift_disparity"):
        assert np.isfinite(summary["overall"]["depth"][protocol]["abs_rel"])
    assert summary["sequences"]["dataset8_keyframe1"]["frames"] == 5
    assert (out / "results.md").is_file() and summary["weights"] == str(ckpt)
