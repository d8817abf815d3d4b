"""Stopping `python -m endo3r.reconstruct`: Ctrl-C or SIGTERM after a frame finishes the folder with the frames so
far, then exits 130 / 143 (so `make reconstruct && make export` stops) with a last line saying where they are; a
second Ctrl-C in the closing steps says truly what is complete."""

from __future__ import annotations

import json
import os
import signal

import cv2
import numpy as np
import pytest
import torch

import endo3r.export.plot as plot
import endo3r.reconstruct as reconstruct
from endo3r.export.writer import ResultWriter

ARGS = ["random_init=true", "model=tiny", "policy=spann3r", "flow=null", "preview=false", "fov=false"]
ARGS += ["pnp={backend: opencv, max_points: 200, ransac_iters: 20}", "images=false"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(0)
    for i in range(5):
        small = rng.integers(0, 255, (8, 10, 3), dtype=np.uint8)
        cv2.imwrite(str(path / f"{i}.png"), cv2.resize(small, (80, 64), interpolation=cv2.INTER_CUBIC))
    return path


def _stop_at_frame(monkeypatch, index, stop):
    real = ResultWriter.add

    def add(self, r):
        if r.index == index:
            stop()
        real(self, r)

    monkeypatch.setattr(ResultWriter, "add", add)


def _ctrl_c():
    raise KeyboardInterrupt


def _sigterm():
    os.kill(os.getpid(), signal.SIGTERM)


@pytest.mark.parametrize(("stop", "status", "how"), [(_ctrl_c, 130, "Ctrl-C"), (_sigterm, 143, "SIGTERM")])
def test_a_stopped_run_keeps_its_frames_and_exits_with_the_signal_status(
    folder, tmp_path, monkeypatch, capsys, stop, status, how
):
    torch.set_num_threads(1)
    out = tmp_path / "out"
    _stop_at_frame(monkeypatch, 3, stop)
    before = signal.getsignal(signal.SIGTERM)
    assert reconstruct.cli([f"input={folder}", f"out={out}", *ARGS]) == status
    assert signal.getsignal(signal.SIGTERM) == before  # the handler is the run's only
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frames"] == 3 and meta["interrupted"] is True
    assert len((out / "trajectory.txt").read_text().splitlines()) == 3
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == (
        f"endo3r.reconstruct: {how}: interrupted after frame 2: the 3 frames so far are in {out}/ (meta.json "
        '"interrupted": true)'
    )


def test_a_second_ctrl_c_at_the_trajectory_figure_says_what_is_complete(folder, tmp_path, monkeypatch, capsys):
    torch.set_num_threads(1)
    out = tmp_path / "out"
    _stop_at_frame(monkeypatch, 3, _ctrl_c)

    def ctrl_c_again(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(plot, "plot_trajectory", ctrl_c_again)
    assert reconstruct.cli([f"input={folder}", f"out={out}", *ARGS]) == 130
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"endo3r.reconstruct: Ctrl-C: interrupted while drawing trajectory.png: {out}/ holds")
    assert "without it" in last and not (out / "trajectory.png").exists()
    assert json.loads((out / "meta.json").read_text())["frames"] == 3  # complete, and it names no trajectory.png


def test_a_run_to_the_end_still_exits_0(folder, tmp_path):
    torch.set_num_threads(1)
    assert reconstruct.cli([f"input={folder}", f"out={tmp_path / 'out'}", *ARGS]) == 0
    assert json.loads((tmp_path / "out" / "meta.json").read_text())["frames"] == 5
