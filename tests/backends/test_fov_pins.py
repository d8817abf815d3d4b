"""The field-of-view mask of a scope whose image circle is cut by the sensor: `margin_px` erodes only at the dark
rim, never at the rows the frame border cuts, which are scene."""

from __future__ import annotations

import numpy as np

from endo3r.backends.fov import FovParams, detect_fov


def test_the_margin_erodes_only_at_the_dark_rim_not_at_the_image_border():
    """A scope whose image circle is wider than the sensor's height (the usual laparoscope: the circle is cut at the
    top and bottom) sees the scene right up to rows 0 and H-1. `margin_px` trims the soft rim next to the dark
    surround; it must not also trim the rows the frame border cuts, which are scene."""
    h, w = 120, 200
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    inside = np.hypot(u - (w - 1) / 2, v - (h - 1) / 2) < 80  # radius 80 > h / 2: cut at top and bottom
    rng = np.random.default_rng(0)
    frames = []
    for t in range(3):
        img = 100 + 60 * np.sin(u / 4.0 + t) * np.cos(v / 5.0)
        img = np.where(inside, img, 5) + rng.normal(0, 2, img.shape)
        frames.append(np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, -1))
    mask = detect_fov(frames, FovParams(margin_px=2))
    centre = slice(w // 2 - 20, w // 2 + 20)
    assert mask[0, centre].all() and mask[-1, centre].all()  # the cut rows stay inside
    # the dark surround left and right stays outside
    assert not mask[h // 2, :15].any() and not mask[h // 2, -15:].any()
