"""`check_K`, the one check of a 3x3 intrinsics matrix (reconstruct's `intrinsics=` matrix, an output folder's
K.txt, the matrix `pinhole_K` builds): each refusal names the source and what was wrong."""

from __future__ import annotations

import numpy as np
import pytest

from endo3r.data._common import check_K
from endo3r.data.schema import DataError
from endo3r.reconstruct import _intrinsics_matrix

GOOD = [[300.0, 0.0, 160.0], [0.0, 310.0, 128.0], [0.0, 0.0, 1.0]]


def _with(entry: tuple[int, int], value) -> list[list]:
    K = [row[:] for row in GOOD]
    K[entry[0]][entry[1]] = value
    return K


@pytest.mark.parametrize(
    ("K", "message"),
    [
        ([[1.0, 0.0], [0.0, 1.0]], "src: expected a 3x3 matrix, got shape (2, 2)"),
        ([["a", 0, 0], [0, 1, 0], [0, 0, 1]], "src: expected a 3x3 matrix of numbers, got [['a', 0, 0],"),
        (_with((1, 2), np.nan), "src: expected finite intrinsics, got K[1, 2] = nan"),
        (_with((2, 0), np.inf), "src: expected finite intrinsics, got K[2, 0] = inf"),  # before the last-row test
        (_with((1, 1), 0.0), "src: expected positive focal lengths, got fx = K[0, 0] = 300.0, fy = K[1, 1] = 0.0"),
        (_with((0, 0), -300.0), "src: expected positive focal lengths, got fx = K[0, 0] = -300.0, fy = K[1, 1] = 310"),
        (_with((2, 1), 0.5), "src: expected a last row [0, 0, 1], got [0.0, 0.5, 1.0]"),
    ],
)
def test_a_bad_matrix_is_refused_naming_the_source_and_the_fault(K, message):
    for error in (ValueError, DataError):
        with pytest.raises(error) as err:
            check_K(K, "src", error)
        assert str(err.value).startswith(message), str(err.value)


def test_a_good_matrix_comes_back_as_float64():
    K = check_K(np.array(GOOD, np.float32), "src")
    assert K.dtype == np.float64 and K.shape == (3, 3)
    np.testing.assert_array_equal(K, GOOD)


def test_reconstruct_intrinsics_given_as_a_matrix_go_through_it():
    np.testing.assert_array_equal(_intrinsics_matrix(GOOD), GOOD)
    with pytest.raises(ValueError, match=r"^intrinsics: expected a last row \[0, 0, 1\], got \[0\.0, 0\.0, 2\.0\]$"):
        _intrinsics_matrix(_with((2, 2), 2.0))
    with pytest.raises(ValueError, match=r"^intrinsics: expected finite intrinsics, got K\[0, 2\] = nan$"):
        _intrinsics_matrix(_with((0, 2), np.nan))
    with pytest.raises(ValueError, match=r"^intrinsics: expected positive focal lengths, got fx = K\[0, 0\] = 0\.0"):
        _intrinsics_matrix(_with((0, 0), 0.0))
