"""Options of the other frame source are refused, not ignored: mix= / cache_root= / prepare_overrides= pick the
prepared (rectified) cache and mean nothing for raw frames, source_options= is for the adapter's raw frames alone;
and a root= that does not exist is named as root=, not blamed on ENDO3R_RAW."""

from __future__ import annotations

import re

import pytest

from endo3r.evaluation import evaluate


@pytest.fixture
def no_scoring(monkeypatch):
    def refuse(*_args, **_kwargs):
        raise AssertionError("scored although an option did not apply")

    monkeypatch.setattr(evaluate, "evaluate_sequences", refuse)


@pytest.fixture
def raw(tmp_path):
    from endo3r.data.synthetic import SyntheticConfig, generate, save_npz

    clip = generate(SyntheticConfig(num_frames=2, width=64, height=48, texture_face_px=32, seed=8))
    save_npz(clip, tmp_path / "sequence_0001.npz")
    return tmp_path


ARGS = ["random_init=true", "model=tiny", "flow=null"]


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["mix=nope"], "mix=nope"),
        (["prepare_overrides=[foo]"], "prepare_overrides=['foo']"),
        (["cache_root=/somewhere", "mix=m"], "mix=m, cache_root=/somewhere"),
    ],
)
def test_rectified_options_with_raw_frames_are_refused_naming_them(raw, tmp_path, no_scoring, extra, named):
    argv = [f"root={raw}", "dataset=synthetic", "frame_source=raw", f"out={tmp_path / 'ev'}", *ARGS, *extra]
    with pytest.raises(
        ValueError, match=rf"{re.escape(named)}: only for frame_source=rectified .*\(frame_source=raw\)"
    ):
        evaluate.main(argv)
    assert not (tmp_path / "ev").exists()


def test_a_raw_default_frame_source_says_why_it_is_raw(tmp_path, no_scoring):
    # hamlyn: no mix prepares it, so its default frame source is raw, and mix= would pick nothing
    argv = [f"root={tmp_path}", "dataset=hamlyn", f"out={tmp_path / 'ev'}", *ARGS, "mix=nope"]
    with pytest.raises(ValueError, match=r"mix=nope: only for frame_source=rectified .* default for hamlyn"):
        evaluate.main(argv)


def test_source_options_with_rectified_frames_are_refused(tmp_path, no_scoring):
    argv = ["dataset=synthetic", "frame_source=rectified", "source_options={fps: 3}", *ARGS]
    with pytest.raises(ValueError, match=r"source_options=\{'fps': 3\}: only for frame_source=raw"):
        evaluate.main(argv)


def test_a_root_that_does_not_exist_is_named_as_root(tmp_path, no_scoring, monkeypatch):
    monkeypatch.delenv("ENDO3R_RAW", raising=False)
    missing = tmp_path / "does" / "not" / "exist"
    with pytest.raises(Exception, match=rf"root={missing}: no such folder") as err:
        evaluate.main([f"root={missing}", "dataset=hamlyn", *ARGS])
    assert "ENDO3R_RAW" not in str(err.value)
