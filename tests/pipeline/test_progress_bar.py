"""`pipeline.progress.progress_bar`: plain lines (no `\\r`, no escapes) into anything that is not a terminal, at most
one per interval plus a final one, and tqdm's bar on a terminal."""

from __future__ import annotations

import io

import pytest
from tqdm import tqdm

from pipeline import progress
from pipeline.progress import LogBar, progress_bar


class _Clock:
    """A fake `pipeline.progress._now`: time moves only when the test says."""

    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock(monkeypatch) -> _Clock:
    fake = _Clock()
    monkeypatch.setattr(progress, "_now", fake)
    return fake


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_bar_writes_a_line_per_interval_and_a_final_one(clock):
    out = io.StringIO()
    bar = progress_bar(total=10, desc="rectify seq_0", unit="frame", file=out, every_s=30)
    assert isinstance(bar, LogBar)
    for _ in range(10):
        clock.t += 10  # one frame per 10 s: lines after frames 3, 6 and 9 (30 s apart), then the final one
        bar.update()
    bar.close()
    bar.close()  # a second close writes nothing more
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert [line.split(" [")[0] for line in lines] == [
        "rectify seq_0: 30% 3/10",
        "rectify seq_0: 60% 6/10",
        "rectify seq_0: 90% 9/10",
        "rectify seq_0: 100% 10/10",
    ]
    assert lines[-1] == "rectify seq_0: 100% 10/10 [01:40<00:00, 10.00s/frame]"  # elapsed, ETA and rate as tqdm's


def test_a_short_loop_leaves_only_its_final_line_and_iteration_passes_everything_through(clock):
    out = io.StringIO()
    assert list(progress_bar(range(4), desc="check", unit="seq", file=out)) == [0, 1, 2, 3]
    assert out.getvalue().count("\n") == 1 and out.getvalue().startswith("check: 100% 4/4 [")  # total from len()


def test_a_loop_stopped_by_an_error_keeps_how_far_it_got(clock):
    out = io.StringIO()
    with pytest.raises(RuntimeError):
        for i in progress_bar(range(5), desc="evaluate", file=out):
            if i == 2:
                raise RuntimeError("frame 2 is broken")
    assert out.getvalue().startswith("evaluate: 40% 2/5 [")


def test_every_s_zero_is_a_line_per_update_and_no_total_drops_the_percentage(clock):
    out = io.StringIO()
    with progress_bar(desc="video_depth_anything", unit="frame", file=out, every_s=0, initial=1) as bar:
        bar.update(2)
        bar.update(3)
    assert [line.split(" [")[0] for line in out.getvalue().splitlines()] == [
        "video_depth_anything: 3",
        "video_depth_anything: 6",
    ]  # the close adds nothing: the last line already showed 6


def test_a_disabled_bar_writes_nothing_but_still_iterates(clock):
    out = io.StringIO()
    assert list(progress_bar(range(3), desc="quiet", disable=True, file=out, every_s=0)) == [0, 1, 2]
    assert out.getvalue() == ""


def test_a_manual_log_bar_cannot_be_iterated(clock):
    with pytest.raises(TypeError, match="'fps' was made without an iterable"):
        list(progress_bar(desc="fps", file=io.StringIO()))


def test_a_file_gets_lines_and_a_terminal_gets_tqdm(tmp_path):
    log = tmp_path / "job.log"
    with log.open("w") as f:
        for _ in progress_bar(range(3), desc="into a file", file=f):
            pass
    assert "\r" not in log.read_text() and log.read_text().startswith("into a file: 100% 3/3 [")

    term = _Terminal()
    bar = progress_bar(range(3), desc="on a terminal", file=term)
    assert isinstance(bar, tqdm)
    list(bar)
    assert "\r" in term.getvalue()  # tqdm redraws its line in place there
