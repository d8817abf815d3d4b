"""SIGTERM mid-evaluation ends it as Ctrl-C does: the staging folder beside out= is removed and the exit is 143."""

from __future__ import annotations

import os
import signal

import pytest

from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from endo3r.evaluation import evaluate


@pytest.mark.skipif(not hasattr(signal, "pause"), reason="POSIX signals")
def test_sigterm_while_scoring_removes_the_staging_folder_and_exits_143(tmp_path, monkeypatch):
    save_npz(
        generate(SyntheticConfig(num_frames=3, width=64, height=48, texture_face_px=32, seed=3)), tmp_path / "s.npz"
    )

    def terminated(*_args, **_kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        signal.pause()  # the handler raises at the next bytecode; never passed once it did

    monkeypatch.setattr(evaluate, "evaluate_sequences", terminated)
    before = signal.getsignal(signal.SIGTERM)
    argv = [f"root={tmp_path}", "dataset=synthetic", "frame_source=raw", "random_init=true", "model=tiny"]
    assert evaluate.cli([*argv, f"out={tmp_path / 'ev'}"]) == 143
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.npz"]  # no .ev.partial-..., no ev
    assert signal.getsignal(signal.SIGTERM) is before  # the command's handler does not outlive it
