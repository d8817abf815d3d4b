"""Default method names of `make report`: a training run's name for its checkpoints (every run has a last.ckpt),
`<mix>/<exp>` where one `<exp>` trained in two mixes, a released file's stem."""

import json

import pytest

from endo3r.evaluation.labels import RANDOM_LABEL, checkpoint_label, folder_name, run_folder
from endo3r.evaluation.report import collect_rows


@pytest.mark.parametrize(
    ("ckpt", "short", "qualified"),
    [
        ("runs/synthetic/debug/checkpoints/last.ckpt", "debug", "synthetic/debug"),
        ("/abs/runs/hybrid/base/checkpoints/last.ckpt", "base", "hybrid/base"),
        ("runs/hybrid/base/hpc_ckpt_3.ckpt", "base", "hybrid/base"),  # SLURM's requeue file of the same run
        (
            "runs/hybrid/base/checkpoints/epoch=3-step=800.ckpt",
            "base (epoch=3-step=800)",
            "hybrid/base (epoch=3-step=800)",
        ),
        ("weights/endo3r.pth", "endo3r", "endo3r"),
        ("mine.pth", "mine", "mine"),
        ("elsewhere/last.ckpt", "last", "last"),  # a lone last.ckpt outside a run folder: nothing better to say
        (None, RANDOM_LABEL, RANDOM_LABEL),
    ],
)
def test_checkpoint_label(ckpt, short, qualified):
    assert checkpoint_label(ckpt) == short
    assert checkpoint_label(ckpt, qualified=True) == qualified


def test_run_folder_and_folder_name():
    assert str(run_folder("runs/a/b/checkpoints/last.ckpt")) == "runs/a/b"
    assert run_folder("runs/a/b/checkpoints/last.pth") is None
    assert folder_name("hybrid/base (epoch=3)") == "hybrid_base_epoch_3"


def _copy(src, dst, ckpt):
    summary = json.loads((src / "summary.json").read_text())
    summary["config"]["ckpt"] = ckpt
    summary["config"]["random_init"] = False
    dst.mkdir(parents=True)
    (dst / "summary.json").write_text(json.dumps(summary))
    return dst


def test_report_labels_runs_by_name_not_last(runs, tmp_path):
    ckpts = {
        "a": "runs/synthetic/debug/checkpoints/last.ckpt",
        "b": "runs/hybrid/base/checkpoints/last.ckpt",
        "c": "runs/synthetic/base/checkpoints/last.ckpt",
        "d": "/data/endo3r.pth",
    }
    dirs = [_copy(runs[0], tmp_path / name, ckpt) for name, ckpt in ckpts.items()]
    labels = [r.label for r in collect_rows(dirs)]
    # debug is one run's name; base trained in two mixes, so those two say which; the released file is its stem
    assert labels == ["debug", "hybrid/base", "synthetic/base", "endo3r"]
    # alone, a run is its <exp>
    assert [r.label for r in collect_rows(dirs[1:2])] == ["base"]
