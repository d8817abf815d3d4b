"""The StereoMIS adapter's timestamps are relative to the first pose: real groundtruth.txt files carry absolute
times, which the synthetic clip (starting at 0) cannot tell apart, so the test shifts them."""

from __future__ import annotations

import pytest

from endo3r.data import open_dataset
from endo3r.data.layouts import write_layout


def test_stereomis_timestamps_are_relative_to_the_first_pose(clip, tmp_path):
    """The module docstring: timestamps relative to the first. Real groundtruth.txt files carry absolute (epoch or
    recorder) times; the synthetic clip starts at 0, where relative and absolute agree, so the file is shifted."""
    write_layout(clip, "stereomis", tmp_path, index=1)
    (gt,) = tmp_path.rglob("groundtruth.txt")
    lines = []
    for line in gt.read_text().splitlines():
        parts = line.split()
        if parts and not line.startswith("#"):
            parts[0] = repr(float(parts[0]) + 1000.0)
        lines.append(" ".join(parts))
    gt.write_text("\n".join(lines) + "\n")
    (seq,) = open_dataset("stereomis", tmp_path, {})
    times = [f.timestamp for f in seq.frames()]
    assert times == pytest.approx([t - clip.timestamps[0] for t in clip.timestamps], abs=1e-6)
