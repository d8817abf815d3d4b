"""Pins of `endo3r.data.check` that its clip-based tests cannot tell apart: the clip's frames are all valid and
evenly timed, so a check that let a bad K, an RGBA image, a NaN or repeated timestamp or a fractional `frames=`
through, or counted unknown depth as valid, would still pass them; likewise the command-line helpers (the next
command's mix, `--datasets`, the wrong-root hint) on the inputs those tests never give."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from _clips import H, T, W
from test_adapter_labels_review import _c3vd
from test_check import MemorySequence, _configs, memory_sequence

from endo3r.cli import next_command as project_command
from endo3r.cli import prepare_line
from endo3r.data import check
from endo3r.data.check import (
    check_dataset,
    check_sequence,
    format_table,
    frame_selection,
    mix_datasets,
    next_command,
    split_arguments,
)


def test_frames_must_be_a_whole_number_as_written():
    """A yaml `frames: 2.5` or `frames=02` is a mistake to name, not an every-2nd selection."""
    for bad in (2.5, "02", "+2", 2.0):
        with pytest.raises(ValueError, match=r"config key frames="):
            frame_selection(bad, 5)
    assert frame_selection(" 2 ", 5) == {0, 2, 4}


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"image": np.zeros((H, W, 4), np.uint8)}, f"left image is uint8 ({H}, {W}, 4), expected RGB uint8"),
        (
            {"K": np.diag([500.0, 0.0, 1.0])},
            "K: expected positive focal lengths, got fx = K[0, 0] = 500.0, fy = K[1, 1] = 0.0",
        ),
        (
            {"K": np.array([[500.0, 0, 64], [0, 500.0, 48], [0, 0, 2.0]])},
            "K: expected a last row [0, 0, 1], got [0.0, 0.0, 2.0]",
        ),
        (
            {"K": np.array([[500.0, 0, np.nan], [0, 500.0, 48], [0, 0, 1.0]])},
            "K: expected finite intrinsics, got K[0, 2] = nan",
        ),
    ],
)
def test_each_bad_image_or_K_is_named(clip, override, message):
    rep = check_sequence(memory_sequence(clip, {1: override}), "all")
    assert not rep.ok and message in rep.error and "/mem/seq (frame 1)" in rep.error


def test_depth_valid_is_the_mean_fraction_of_known_pixels_over_checked_frames(clip):
    """Zero is "unknown", never valid: frames 0 / 2 / 4 with 1/4, all and none of their pixels known average 5/12."""
    known = {0: H * W // 4, 2: H * W, 4: 0}
    overrides = {}
    for t, n in known.items():
        depth = np.zeros(H * W, np.float32)
        depth[:n] = 40.0
        overrides[t] = {"depth_gt": depth.reshape(H, W)}
    rep = check_sequence(memory_sequence(clip, overrides), "2")
    assert rep.ok, rep.error
    assert rep.checked == 3 and rep.has["depth_gt"] == 3
    assert rep.depth_valid == pytest.approx((0.25 + 1.0 + 0.0) / 3)
    assert "depth_gt (42% valid)" in format_table([rep])


def test_has_column_says_how_many_checked_frames_carry_a_field(clip):
    rep = check_sequence(memory_sequence(clip, {0: {"T_wc": None}}), "all")
    assert rep.ok and rep.has["T_wc"] == T - 1
    line = format_table([rep]).splitlines()[2]
    assert f"T_wc {T - 1}/{T}" in line and "K, depth_gt" in line and line.rstrip().endswith("ok")


@pytest.mark.parametrize(
    ("T_wc", "message"),
    [
        (
            np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]),
            "T_wc's last row is [0.0, 0.0, 1.0, 1.0]",
        ),
        # 1e-3 off orthonormal: a scale drift the 1e-4 tolerance catches
        (np.diag([1.0, 1.0, 1.001, 1.0]), "T_wc's rotation is not a rotation (max |R^T R - I| = 2.00e-03"),
    ],
)
def test_a_pose_off_rigid_by_little_is_named(clip, T_wc, message):
    rep = check_sequence(memory_sequence(clip, {T - 1: {"T_wc": T_wc}}), "ends")
    assert not rep.ok and message in rep.error and f"(frame {T - 1})" in rep.error


def test_a_repeated_timestamp_is_not_increasing(clip):
    """Two frames at one time cannot both be video frames: strictly increasing, as the docstring says."""
    rep = check_sequence(memory_sequence(clip, {2: {"timestamp": float(clip.timestamps[1])}}), "ends")
    assert not rep.ok and "frame 2): timestamp" in rep.error and "expected finite, increasing" in rep.error


@dataclass
class _Overstated(MemorySequence):
    """A sequence whose count over-states what it yields by up to `slack` frames, as a mono video container may."""

    slack: int = 0
    listed: int = 0

    def __len__(self) -> int:
        return self.listed

    @property
    def length_slack(self) -> int:
        return self.slack


def _overstated(clip, listed: int, slack: int) -> _Overstated:
    seq = memory_sequence(clip)
    return _Overstated(dataset="mem", id="seq", root=seq.root, items=seq.items, listed=listed, slack=slack)


def test_a_shortfall_of_exactly_the_slack_is_ok_one_more_is_not(clip):
    rep = check_sequence(_overstated(clip, T + 2, 2))
    assert rep.ok, rep.error
    assert rep.frames == T and rep.checked == 2  # frame 0 and the real last frame
    assert f"yielded {T} frames, it lists {T + 3}" in check_sequence(_overstated(clip, T + 3, 2)).error


def test_an_empty_sequence_is_an_error():
    rep = check_sequence(MemorySequence(dataset="mem", id="seq", root=Path("/mem/seq"), items=[]))
    assert rep.error == "/mem/seq (sequence seq): no frames" and rep.size is None


def test_without_a_mix_the_next_command_uses_the_first_mix_by_name_listing_every_dataset(tmp_path):
    cfg = _configs(tmp_path)  # mix `both` lists scared and hamlyn
    for name, datasets in (("all", ["scared", "hamlyn"]), ("zz", ["scared", "hamlyn"]), ("aa", ["hamlyn"])):
        entries = ", ".join(f"{{name: {d}, weight: 1}}" for d in datasets)
        (cfg / "mixes" / f"{name}.yaml").write_text(f"datasets: [{entries}]\n")
    # `aa` sorts first but lacks scared; of the three listing both, `all` sorts first
    want = prepare_line("all", ["--configs-dir", str(cfg), "--datasets", "scared,hamlyn"])
    assert next_command(None, ["scared", "hamlyn"], None, cfg) == want
    nothing = next_command(None, ["c3vd"], None, cfg)
    # the evaluation it suggests instead reads the same configs folder, in the form the user can run here
    evaluate = project_command("eval", f"configs_dir={cfg}", "dataset=<id>", "...")
    assert nothing.startswith("nothing to prepare: no mix in") and nothing.endswith(f"raw frames: {evaluate})")


def test_datasets_flag_followed_by_another_flag_has_no_value():
    """`--datasets --workers 4` forgot the ids: refused, rather than checking a dataset named `--workers`."""
    with pytest.raises(ValueError, match=r"--datasets takes comma-separated dataset ids"):
        split_arguments(["--datasets", "--workers", "4"])


def _probed(monkeypatch, root: Path, options: dict) -> list[Path]:
    """The folders `_root_hint` tries as the real root (none holds a sequence here)."""
    probed: list[Path] = []
    monkeypatch.setattr(check, "_sequences_in", lambda adapter, opts, folder: probed.append(folder) or 0)
    assert check._root_hint("d", check._Source(root, False, "cholec80", options)) == ""
    return probed


def test_root_hint_tries_two_parents_and_the_first_twenty_children(tmp_path, monkeypatch):
    root = tmp_path / "a" / "raw"
    for i in range(25):
        (root / f"sub{i:02d}").mkdir(parents=True)
    (root / ".hidden").mkdir()
    probed = _probed(monkeypatch, root, {})
    assert probed == [root.parent, root.parent.parent, *(root / f"sub{i:02d}" for i in range(20))]


def test_root_hint_never_tries_a_parent_with_a_recursive_glob(tmp_path, monkeypatch):
    """A `**` glob run on a folder above the root could walk a whole disk; a glob in a list option counts too."""
    root = tmp_path / "raw"
    (root / "sub").mkdir(parents=True)
    for options in ({"video_glob": "**/*.mp4"}, {"globs": ["*.mp4", "x/**/*.avi"]}):
        assert _probed(monkeypatch, root, options) == [root / "sub"]


def test_a_nan_timestamp_is_named(clip):
    """NaN compares false with everything, so only the finiteness test catches it (and every later frame's too)."""
    rep = check_sequence(memory_sequence(clip, {2: {"timestamp": float("nan")}}), "ends")
    assert not rep.ok and "frame 2): timestamp nan s after" in rep.error


def test_a_mix_listing_bare_names_is_refused(tmp_path):
    (tmp_path / "mixes").mkdir()
    (tmp_path / "mixes" / "m.yaml").write_text("datasets: [scared, hamlyn]\n")
    with pytest.raises(
        ValueError, match=r"m\.yaml: datasets\[0\] must be a mapping with a string 'name', got 'scared'"
    ):
        mix_datasets("m", tmp_path)


def test_exclusions_are_added_to_the_skipped_folder_note_not_put_in_its_place(tmp_path):
    """Both say what was not checked: a folder the adapter left out (counted in the summary) and an excluded id."""
    root = _c3vd(tmp_path / "c3vd", np.full((8, 10), 1000, np.uint16))
    shutil.copytree(root / "seq1", root / "seq2")
    (root / "seq3").mkdir()  # lost its pose.txt
    source = {"adapter": "c3vd", "root": str(root), "options": {}}
    reports, note = check_dataset("c3vd", source=source, exclude=["seq2"])
    assert [r.id for r in reports] == ["seq1"] and reports[0].ok, reports[0].error
    assert not note.fatal and note.skipped == 1
    assert note.message.startswith(f"1 folder(s) not read as sequences ({root / 'seq3'}: no pose.txt)")
    assert note.message.endswith("; 1 sequence(s) excluded, not checked (exclude: seq2)")
