"""`make demo` end to end on a very short clip: every output the README promises is written, and the summary's
numbers against the generator's ground truth are finite."""

import json
import math

import numpy as np

from endo3r.demo import main


def test_demo_writes_every_output(tmp_path):
    summary = main(["frames=4", f"out={tmp_path}"])
    for name in ("trajectory.txt", "K.txt", "points.ply", "summary.json"):
        assert (tmp_path / name).is_file(), name
    assert len(list((tmp_path / "frames").glob("*.png"))) == 4
    assert len(list((tmp_path / "depth").glob("*.npy"))) == 4
    assert json.loads((tmp_path / "summary.json").read_text())["frames"] == 4
    assert all(math.isfinite(v) for v in summary["depth_median_scaled"].values())
    assert summary["weights"] == "random" and summary["policy"] == "endo3r"
    traj = np.loadtxt(tmp_path / "trajectory.txt")
    assert traj.shape == (4, 8) and np.isfinite(traj).all()
