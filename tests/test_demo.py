"""`make demo` end to end on short held-out clips: every output the README promises is written, the summary's
numbers are finite, and the shipped tiny checkpoint beats random weights against the generator's ground truth.

Thresholds of the checkpoint test, measured on the 8-frame clip of seed 100 (the training seeds are 0..11) with
OMP_NUM_THREADS=1: the shipped weights give AbsRel 0.034 / delta1 0.988 after median scaling (24 frames: 0.040 /
0.980; seed 101: 0.038 / 0.989), the same with 2 threads. Random weights' numbers depend on the torch thread count:
AbsRel 0.51 / delta1 0.34 with 1 thread, 0.69 / 0.26 with 2 (24 frames: 0.48 with 1, 0.51 with 2; seed 101: 1.03
with either). The bounds leave the trained model a 3x margin and sit far from anything random weights reach, so a
broken checkpoint, loader, model or camera path fails them.
"""

import json
import math

import numpy as np
import pytest

from endo3r.demo import demo_weights_path, main

CKPT_ABS_REL_MAX = 0.10
"""AbsRel (median-scaled) the shipped weights must stay under on the held-out clip (measured 0.034)."""
CKPT_DELTA1_MIN = 0.90
"""delta < 1.25 the shipped weights must reach on the held-out clip (measured 0.988)."""
MARGIN = 0.25
"""The shipped weights' AbsRel must be below this fraction of random weights' AbsRel (measured 0.067 with 1
thread, 0.050 with 2)."""


def test_demo_writes_every_output(tmp_path):
    summary = main(["frames=4", f"out={tmp_path}", "random_init=true"])
    for name in ("trajectory.txt", "K.txt", "points.ply", "summary.json"):
        assert (tmp_path / name).is_file(), name
    assert len(list((tmp_path / "frames").glob("*.png"))) == 4
    assert len(list((tmp_path / "depth").glob("*.npy"))) == 4
    assert json.loads((tmp_path / "summary.json").read_text())["frames"] == 4
    assert all(math.isfinite(v) for v in summary["depth_median_scaled"].values())
    assert summary["weights"] == "random" and summary["policy"] == "endo3r"
    traj = np.loadtxt(tmp_path / "trajectory.txt")
    assert traj.shape == (4, 8) and np.isfinite(traj).all()


def test_demo_uses_the_shipped_weights_by_default_and_they_beat_random_ones(tmp_path):
    args = ["frames=8", "seed=100"]
    trained = main([*args, f"out={tmp_path / 'trained'}"])
    random = main([*args, f"out={tmp_path / 'random'}", "random_init=true"])
    assert trained["weights"] == str(demo_weights_path()) and random["weights"] == "random"
    d_t, d_r = trained["depth_median_scaled"], random["depth_median_scaled"]
    assert d_t["abs_rel"] < CKPT_ABS_REL_MAX, d_t
    assert d_t["abs_rel"] < MARGIN * d_r["abs_rel"], (d_t, d_r)
    assert d_t["delta1"] > CKPT_DELTA1_MIN and d_t["delta1"] > d_r["delta1"], (d_t, d_r)


def test_demo_names_the_rebuild_command_when_the_weights_are_missing(tmp_path, monkeypatch):
    import endo3r.demo as demo

    monkeypatch.setattr(demo, "demo_weights_path", lambda: tmp_path / "absent.pth")
    with pytest.raises(FileNotFoundError, match="python -m endo3r.demo_train"):
        main(["frames=2", f"out={tmp_path}"])


def test_trajectory_figure_with_aligned_ground_truth(tmp_path):
    pytest.importorskip("matplotlib")
    import cv2

    from endo3r.export.plot import main as plot_main
    from endo3r.export.plot import plot_trajectory

    t = np.linspace(0, 1, 12)
    gt = np.tile(np.eye(4), (12, 1, 1))
    gt[:, :3, 3] = np.stack([10 * t, np.sin(3 * t), 2 * t], -1)
    est = gt.copy()
    est[:, :3, 3] = 0.5 * gt[:, :3, 3] + 3.0  # a scaled, shifted copy: Sim(3) puts it on the truth
    png = plot_trajectory(est, tmp_path / "t.png", gt)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 300
    with pytest.raises(ValueError, match="11 ground-truth poses"):
        plot_trajectory(est, tmp_path / "u.png", gt[:11])
    (tmp_path / "run").mkdir()
    lines = [f"{i} {x:.6f} {y:.6f} {z:.6f} 0 0 0 1" for i, (x, y, z) in enumerate(est[:, :3, 3])]
    (tmp_path / "run" / "trajectory.txt").write_text("\n".join(lines) + "\n")
    assert plot_main([str(tmp_path / "run")]) == 0 and (tmp_path / "run" / "trajectory.png").is_file()


def test_demo_with_a_scope_circle_finds_the_true_field_of_view(tmp_path):
    summary = main(["frames=4", f"out={tmp_path}", "realism.fov_radius=0.85"])
    assert summary["fov_iou"] > 0.95  # the detected view against the generator's ground-truth circle
    assert summary["depth_median_scaled"]["abs_rel"] < 0.1  # the shipped weights still see the scene inside it
    with pytest.raises(ValueError, match=r"unknown realism key\(s\) \['fov_radus'\]"):
        main(["frames=3", f"out={tmp_path / 'bad'}", "realism.fov_radus=0.8"])


def test_bad_policy_fails_before_rendering(tmp_path):
    out = tmp_path / "demo"
    with pytest.raises(ValueError, match="unknown memory policy 'nope'"):
        main(["policy=nope", f"out={out}", "frames=3"])
    assert not out.exists()  # nothing rendered or written


def test_a_rerun_replaces_the_previous_demo_whole_and_a_failed_one_leaves_it(tmp_path, monkeypatch):
    out = tmp_path / "demo"
    main(["frames=5", f"out={out}", "random_init=true", "model=tiny"])
    (out / "notes.txt").write_text("mine")  # the user's file beside the run: carried over
    main(["frames=3", f"out={out}", "random_init=true", "model=tiny"])
    # no frame of the 5-frame run is left beside the 3-frame one
    assert sorted(p.name for p in (out / "frames").iterdir()) == [f"{i:06d}.png" for i in range(3)]
    assert json.loads((out / "summary.json").read_text())["frames"] == 3
    assert (out / "notes.txt").read_text() == "mine"

    import endo3r.export.plot

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(endo3r.export.plot, "plot_trajectory", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        main(["frames=4", f"out={out}", "random_init=true", "model=tiny"])
    # the failed run wrote nothing into out: the 3-frame run is whole
    assert len(list((out / "frames").glob("*.png"))) == 3 and len(list((out / "depth").glob("*.npy"))) == 3
    assert json.loads((out / "summary.json").read_text())["frames"] == 3
    assert [p.name for p in tmp_path.iterdir()] == ["demo"]  # no staging folder left beside it
