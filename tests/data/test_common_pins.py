"""Adapter helpers whose slips would misread raw data quietly: the frame number is the last digit run of the stem,
unnumbered files sort after the numbered ones, a reflection is not a rigid transform, rotation_to_quat returns
w >= 0 and round-trips, safe_id trims separators from the ends, and an integer option refuses True/False."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from endo3r.data._common import (
    check_rigid,
    frame_number,
    parse_options,
    quat_to_rotation,
    rotation_to_quat,
    safe_id,
    sorted_by_number,
)
from endo3r.data.schema import DataError


def test_the_frame_number_is_the_last_digit_run_of_the_stem():
    assert frame_number("seq/cam1_frame_000123.png") == 123
    assert frame_number("run2/img7x0042.jpg") == 42


def test_unnumbered_files_sort_after_the_numbered_ones():
    paths = [Path("notes.png"), Path("f10.png"), Path("f2.png")]
    assert [p.name for p in sorted_by_number(paths)] == ["f2.png", "f10.png", "notes.png"]


def test_a_reflection_is_not_a_rigid_transform():  # orthonormal, but det -1 (a mirrored, left-handed frame)
    T = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(DataError, match="not a proper rotation"):
        check_rigid(T, "poses.txt line 3")


def test_rotation_to_quat_returns_w_non_negative_and_round_trips():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_rotation(q)
        out = rotation_to_quat(R)
        assert out[3] >= 0
        assert np.allclose(out, q if q[3] >= 0 else -q, atol=1e-9)


def test_safe_id_trims_separators_from_the_ends():
    assert safe_id("(seq 1)", "", "left)") == "seq_1__left"  # the ends trimmed; inner runs are kept as they are


def test_an_integer_option_refuses_true_false():  # True would silently become 1
    @dataclasses.dataclass
    class Options:
        stride: int = 1

    with pytest.raises(ValueError, match="toy.options.stride: expected an integer"):
        parse_options(Options, {"stride": True}, "toy")
    assert parse_options(Options, {"stride": 3}, "toy").stride == 3
