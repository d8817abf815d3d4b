"""`check_frame_count`: a video whose stated frame count differs from what its annotations count is refused naming
both (SCARED), or, with `longer="warn"`, read up to the annotations' count with a warning when it is longer
(StereoMIS), refused only when shorter; an unstated count (-1) passes."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from endo3r.data._video import VideoInfo, check_frame_count
from endo3r.data.schema import DataError

V = Path("v.mp4")


def _info(n: int) -> VideoInfo:
    return VideoInfo(n_frames=n, fps=25.0, width=8, height=8)


@pytest.mark.parametrize("n", [4, 6])
def test_by_default_any_other_count_is_refused(n):
    with pytest.raises(DataError) as err:
        check_frame_count(V, _info(n), 5, "frames.txt")
    assert str(err.value) == f"v.mp4: video has {n} frames but frames.txt has 5; expected them to match"


def test_longer_warn_reads_a_longer_video_and_refuses_a_shorter_one(caplog):
    with caplog.at_level(logging.WARNING, logger="endo3r.data._video"):
        check_frame_count(V, _info(7), 5, "gt.txt", longer="warn", counting="poses")
    assert caplog.messages == [
        "v.mp4: video has 7 frames, gt.txt has 5 poses; the 2 frame(s) past the first 5 are dropped"
    ]
    with pytest.raises(DataError) as err:
        check_frame_count(V, _info(4), 5, "gt.txt", longer="warn", counting="poses")
    assert str(err.value) == (
        "v.mp4: video has 4 frames but gt.txt has 5 poses; expected at least 5 frames (the frames of a longer video "
        "past the first 5 are dropped)"
    )


def test_an_equal_or_unstated_count_passes_silently(caplog):
    with caplog.at_level(logging.WARNING, logger="endo3r.data._video"):
        for longer in ("error", "warn"):
            check_frame_count(V, _info(5), 5, "x", longer=longer)
            check_frame_count(V, _info(-1), 5, "x", longer=longer)
    assert not caplog.records


def test_an_unknown_longer_mode_is_a_value_error():
    with pytest.raises(ValueError, match=r"longer must be 'error' or 'warn', got 'drop'"):
        check_frame_count(V, _info(5), 5, "x", longer="drop")
