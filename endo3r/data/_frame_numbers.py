"""The contiguous runs of a set of numbered video frames (gap splitting; the numbers: `_common.frame_number`)."""

from __future__ import annotations


def contiguous_runs(numbers: list[int], step: int = 0) -> tuple[list[range], int]:
    """Split strictly increasing frame numbers into runs without gaps.

    Args:
        numbers: (N,) frame numbers, strictly increasing.
        step: the difference of two consecutive video frames' numbers; 0 = the smallest difference in `numbers`
            (the video's sampling step whenever two adjacent frames are present; 1 for a single frame).

    Returns:
        (runs, step): `runs` are index ranges into `numbers` covering it in order, split wherever two consecutive
        numbers differ by more than `step`; `step` is the one used.

    Raises:
        ValueError: `numbers` empty or not strictly increasing, or `step` < 0.
    """
    if not numbers:
        raise ValueError("contiguous_runs: no frame numbers")
    if step < 0:
        raise ValueError(f"contiguous_runs: step must be >= 0, got {step}")
    diffs = [b - a for a, b in zip(numbers, numbers[1:])]
    if any(d <= 0 for d in diffs):
        raise ValueError(f"contiguous_runs: frame numbers must be strictly increasing, got {numbers}")
    if step == 0:
        step = min(diffs) if diffs else 1
    cuts = [i + 1 for i, d in enumerate(diffs) if d > step]
    bounds = [0, *cuts, len(numbers)]
    return [range(a, b) for a, b in zip(bounds, bounds[1:])], step
