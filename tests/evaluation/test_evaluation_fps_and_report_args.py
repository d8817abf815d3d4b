"""An FPS request that cannot be timed never costs the finished evaluation, and a report asked for a depth protocol
no summary has is an error, not a table of empty columns."""

from __future__ import annotations

import dataclasses
import json

import pytest

from endo3r.data.synthetic import SyntheticConfig, generate, save_npz
from endo3r.evaluation import evaluate
from endo3r.evaluation.evaluate import FPS_WARMUP
from endo3r.evaluation.evaluate import main as evaluate_main
from endo3r.evaluation.report import collect_rows


@pytest.fixture(scope="module")
def short_then_long(tmp_path_factory):
    """sequence_0001 (2 frames: nothing left to time after the warm-up) sorts before sequence_0002 (4 frames)."""
    root = tmp_path_factory.mktemp("raw")
    for seed, frames in ((1, 2), (2, 4)):
        cfg = SyntheticConfig(num_frames=frames, width=64, height=48, texture_face_px=32, seed=seed)
        save_npz(generate(cfg), root / f"sequence_000{seed}.npz")
    return root


def _argv(root, out, *extra):
    return [f"root={root}", "dataset=synthetic", "frame_source=raw", "random_init=true", "model=tiny", f"out={out}",
            "flow=null", *extra]  # fmt: skip


@pytest.mark.parametrize("frames", [-1, 1, FPS_WARMUP])
def test_an_untimeable_fps_frames_is_refused_before_any_scoring(short_then_long, tmp_path, frames):
    out = tmp_path / "eval"
    with pytest.raises(ValueError, match=f"fps_frames={frames}: expected 0"):
        evaluate_main(_argv(short_then_long, out, f"fps_frames={frames}"))
    assert not out.exists()


@pytest.mark.parametrize("length", [0, 1])
def test_a_snippet_length_below_two_is_refused_before_any_scoring(short_then_long, tmp_path, length):
    out = tmp_path / "eval"
    with pytest.raises(ValueError, match=f"snippet_length={length}: expected >= 2"):
        evaluate_main(_argv(short_then_long, out, f"snippet_length={length}"))
    assert not out.exists()


def test_fps_is_timed_on_the_first_sequence_long_enough(short_then_long, tmp_path):
    out = tmp_path / "eval"
    evaluate_main(_argv(short_then_long, out, "fps_frames=4"))
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["sequences"]) == ["sequence_0001", "sequence_0002"]
    assert summary["fps"]["without_flow"]["frames"] == 4 - FPS_WARMUP  # sequence_0002's 4 frames, not 0001's 2
    assert "fps_error" not in summary


def test_no_sequence_long_enough_writes_the_summary_without_fps(short_then_long, tmp_path):
    out = tmp_path / "eval"
    evaluate_main(_argv(short_then_long, out, "fps_frames=3", "sequences=[sequence_0001]"))
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["sequences"]) == ["sequence_0001"] and summary["overall"]["depth"]
    assert "fps" not in summary and "more than 2 frames" in summary["fps_error"]
    (row,) = collect_rows([out])
    assert row.values["fps"] is None
    with pytest.raises(ValueError, match=r"--protocol per_frame_medain: no summary has .*'released'"):
        collect_rows([out], protocol="per_frame_medain")


class _NoImageFrom:
    """A sequence whose frames from `first` on have no image (a gap past the scored max_frames)."""

    def __init__(self, seq, first):
        self._seq, self._first = seq, first

    def __getattr__(self, name):
        return getattr(self._seq, name)

    def frames(self):
        for k, frame in enumerate(self._seq.frames()):
            yield dataclasses.replace(frame, image=None) if k >= self._first else frame


def test_an_fps_frame_without_image_is_recorded_and_the_summary_still_written(short_then_long, tmp_path, monkeypatch):
    opened = evaluate.open_eval_sequences

    def open_with_gap(*args, **kwargs):
        seqs, evaluated = opened(*args, **kwargs)
        return [_NoImageFrom(s, 2) for s in seqs], evaluated

    monkeypatch.setattr(evaluate, "open_eval_sequences", open_with_gap)
    out = tmp_path / "eval"
    # frames 0-1 are scored; the FPS run would read frame 2 too, which the scoring never checked
    evaluate_main(_argv(short_then_long, out, "max_frames=2", "fps_frames=4", "sequences=[sequence_0002]"))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sequences"]["sequence_0002"]["frames"] == 2 and "fps" not in summary
    assert summary["fps_error"] == (
        f"fps_frames=4: {short_then_long}: sequence 'sequence_0002' frame 2 has no image to time"
    )
