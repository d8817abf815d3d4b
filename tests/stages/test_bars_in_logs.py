"""Progress bars written into a log (stderr not a terminal, as under SLURM) are plain lines, with no carriage
returns or cursor escapes, the engine counts units in a line per unit there, and every video_depth pass has a total
(never `0chunk [00:00, ?chunk/s]`)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

from _prepare_overrides import synthetic_overrides

from pipeline import runner
from pipeline.config import compose
from pipeline.progress import progress_bar
from stages._io import frame_bar

REPO = Path(__file__).resolve().parents[2]
UP = "\x1b[A"  # tqdm's cursor-up: how a nested bar redraws its line on a terminal


def _nested(desc: str) -> None:
    with progress_bar(total=2, desc="outer", every_s=0) as outer:
        for _ in frame_bar(range(3), total=3, desc=desc, progress=True):
            pass
        outer.update(2)


def test_a_nested_frame_bar_moves_the_cursor_only_on_a_terminal(capsys, monkeypatch):
    _nested("into a log")
    err = capsys.readouterr().err
    assert err.splitlines() == [line for line in err.split("\n") if line]  # whole lines, nothing blank
    assert "into a log: 100% 3/3 [" in err and "outer: 100% 2/2 [" in err  # each bar's final state is a line
    assert UP not in err and "\r" not in err
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)  # the same code on a terminal nests with cursor moves
    _nested("on a terminal")
    assert UP in capsys.readouterr().err


def test_a_prepare_into_a_log_is_plain_lines_with_totals_on_every_bar(tmp_path, capfd):
    import torch

    torch.set_num_threads(1)
    raw = tmp_path / "raw"  # rendered by the prepare, whose renderer draws a bar too
    cfg = compose(
        REPO / "configs",
        synthetic_overrides(
            raw, tmp_path / "cache", 3, 48, 32, "progress=true", "stages.stereo_depth.params.sgbm.num_disparities=16"
        ),
    )
    capfd.readouterr()
    res = runner.prepare(cfg, runner.RunOptions())
    err = capfd.readouterr().err
    assert res.ok, [(o.stage, o.state, o.message, o.failed) for o in res.outcomes]
    assert UP not in err and "\r" not in err and "\n\n" not in err
    assert "synthetic frames: 100% 3/3 [" in err
    # the engine's unit counter is one plain line per unit here
    assert "rectify[synthetic]: 50% 1/2 [" in err and "pack[synthetic]: 100% 2/2 [" in err
    # each video_depth pass of the stereo backend ends as a line of the log at 3/3 frames, none a bare count
    for desc in ("median 1/2", "median 2/2", "write"):
        assert re.search(rf"video_depth sequence_0000 {desc}: 100% 3/3 \[[^\n]*\n", err), desc
    assert not re.search(r"\d+chunk \[", err)
