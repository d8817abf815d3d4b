"""`endo3r.frames` edge cases: fit_image never returns the caller's buffer, even when no resize is needed, and a
16-bit folder peaking at exactly 1024 is read as 12-bit data, not clipped 10-bit data."""

from __future__ import annotations

import cv2
import numpy as np

from endo3r.frames import fit_image, open_frames


def test_fit_image_owns_its_result_even_when_no_resize_is_needed():
    """The docstring: the result never shares memory with the input, because a capture loop refills its buffer
    while the online loop still holds the fitted frame. A frame already at the model size is the case where
    crop_resize itself returns the input's own memory."""
    buf = np.random.default_rng(0).integers(0, 255, (256, 320, 3), dtype=np.uint8)
    out = fit_image(buf, (256, 320))
    assert not np.shares_memory(out, buf)
    before = out.copy()
    buf[:] = 0  # the capture loop's next frame
    np.testing.assert_array_equal(out, before)


def test_a_16_bit_folder_peaking_at_exactly_two_to_the_ten_is_12_bit_data(tmp_path):
    """A 10-bit image holds 0..1023, so a folder whose maximum is 1024 must be 12-bit data (scaled by 4095), not
    10-bit data clipping its brightest pixels to 255 with a warning."""
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.full((16, 20), 1024 if i == 0 else 512, np.uint16))
    src = open_frames(tmp_path)
    first, *_ = list(src)
    assert src.bit_depth == 12
    assert int(first[0, 0, 0]) == round(1024 * 255 / 4095)
