"""Progress bars written into a log (stderr not a terminal, as under SLURM) carry no cursor escapes, the engine
counts units in plain lines there, and every video_depth pass has a total (never `0chunk [00:00, ?chunk/s]`)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

from _prepare_overrides import synthetic_overrides
from tqdm import tqdm

from pipeline import runner
from pipeline.config import compose
from stages._io import frame_bar

REPO = Path(__file__).resolve().parents[2]
UP = "\x1b[A"  # tqdm's cursor-up: how a nested bar redraws its line on a terminal


def _nested(desc: str) -> None:
    with tqdm(total=2, desc="outer", file=sys.stderr) as outer:
        for _ in frame_bar(range(3), total=3, desc=desc, progress=True):
            pass
        outer.update(2)


def test_a_nested_frame_bar_moves_the_cursor_only_on_a_terminal(capsys, monkeypatch):
    _nested("into a log")
    err = capsys.readouterr().err
    assert "into a log" in err and "0/3" in err  # the bar was drawn
    assert UP not in err
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)  # the same code on a terminal nests with cursor moves
    _nested("on a terminal")
    assert UP in capsys.readouterr().err


def test_a_prepare_into_a_log_has_no_cursor_escapes_and_totals_on_every_bar(tmp_path, capfd):
    import torch

    from stages import GenerateConfig, generate_synthetic

    torch.set_num_threads(1)
    raw = tmp_path / "raw"
    generate_synthetic(raw, GenerateConfig(sequences=2, frames=3, width=48, height=32), progress=False)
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
    assert UP not in err
    # the engine's unit counter is one plain line per unit here
    assert "rectify[synthetic]: 1/2 units\n" in err and "pack[synthetic]: 2/2 units\n" in err
    # each video_depth pass of the stereo backend ends as a line of the log at 3/3 frames, none a bare count
    for desc in ("median 1/2", "median 2/2", "write"):
        assert re.search(rf"video_depth sequence_0000 {desc}: 100%\|[^|]*\| 3/3 \[[^\n]*\n", err), desc
    assert not re.search(r"\d+chunk \[", err)
