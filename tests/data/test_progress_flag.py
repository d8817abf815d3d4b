"""`progress=False` silences the per-frame bars of the layout writers (they show for clips of 50+ frames)."""

from __future__ import annotations

import pytest

from endo3r.data.layouts import write_layout
from endo3r.data.synthetic import SyntheticConfig, generate

FRAMES = 50  # the writers show no bar below this length, so a shorter clip could not tell the flag's effect


@pytest.fixture(scope="module")
def long_clip():
    cfg = SyntheticConfig(
        num_frames=FRAMES, width=32, height=24, texture_face_px=16, vessel_trees=2, seed=0, rig="rectified"
    )
    return generate(cfg)


@pytest.mark.parametrize(("layout", "bar"), [("scared", "scene_points"), ("hamlyn", "hamlyn"), ("c3vd", "c3vd")])
def test_layout_bars_follow_the_progress_flag(long_clip, tmp_path, capfd, layout, bar):
    capfd.readouterr()
    write_layout(long_clip, layout, tmp_path / "quiet", archives=False, progress=False)
    quiet = capfd.readouterr()
    assert f"{bar}:" not in quiet.err and "it/s" not in quiet.err and "%|" not in quiet.err
    write_layout(long_clip, layout, tmp_path / "loud", archives=False, progress=True)
    assert f"{bar}:" in capfd.readouterr().err  # the capture does see a bar when one is drawn


def test_generate_bar_follows_the_progress_flag(capfd):
    cfg = SyntheticConfig(num_frames=2, width=32, height=24, texture_face_px=16, vessel_trees=2, seed=0)
    capfd.readouterr()
    generate(cfg, progress=False)
    assert "synthetic frames" not in capfd.readouterr().err
    generate(cfg, progress=True)
    assert "synthetic frames" in capfd.readouterr().err
