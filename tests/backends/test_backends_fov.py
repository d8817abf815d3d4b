"""`endo3r.backends.fov` in isolation: hand-made frames with a known image circle, a noisy near-black surround,
a dark cavity inside and JPEG compression."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from endo3r.backends.fov import FovEstimator, FovParams, detect_fov

H, W = 192, 256
CX, CY, R = 0.5 * (W - 1), 0.5 * (H - 1), 88.0


def _dist() -> np.ndarray:
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return np.hypot(u - CX, v - CY)


def scope_frame(t: int, radius: float = R, rng: np.random.Generator | None = None) -> np.ndarray:
    """Textured tissue (grey 60..200) inside the circle, a cavity at grey ~6 inside it, a noisy surround
    (grey ~N(6, 4)), through JPEG at quality 80."""
    rng = rng or np.random.default_rng(t)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    tissue = 130 + 70 * np.sin(u / 5.0 + 0.7 * t) * np.cos(v / 7.0 - 0.3 * t)
    img = np.repeat(tissue[..., None], 3, -1) * [1.0, 0.75, 0.65]
    cavity = np.hypot(u - (CX + 12), v - (CY - 6)) < 9  # dark in every frame, but enclosed by tissue
    img[cavity] = 6
    img[_dist() > radius] = 6
    img = img + rng.normal(0, 4, img.shape)
    img = np.clip(img, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)


def test_circle_found_with_dark_cavity_inside():
    frames = [scope_frame(t) for t in range(6)]
    mask = detect_fov(frames)
    truth = _dist() <= R
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou > 0.98, iou
    # Nothing of the surround beyond the pixel next to the rim is taken as inside.
    assert (_dist()[mask] <= R + 1.0).all(), _dist()[mask].max() - R
    cavity = np.hypot(*np.meshgrid(np.arange(W) - (CX + 12), np.arange(H) - (CY - 6))) < 9
    assert mask[cavity].all()


def test_lit_text_in_the_surround_is_not_the_view():
    # capture cards burn a timestamp / patient line into the black border: lit, but not scene
    frames = [scope_frame(t) for t in range(3)]
    for f in frames:
        cv2.putText(f, "12:34:56", (2, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        cv2.rectangle(f, (W - 20, H - 20), (W - 6, H - 6), (200, 200, 200), -1)  # a logo
    mask = detect_fov(frames)
    assert (_dist()[mask] <= R + 1.0).all()
    assert (mask & (_dist() <= R)).sum() / (_dist() <= R).sum() > 0.98


def test_no_surround_is_all_inside():
    rng = np.random.default_rng(1)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    tissue = (120 + 60 * np.sin(u / 4.0) * np.cos(v / 6.0))[..., None] + rng.normal(0, 3, (H, W, 3))
    frame = np.clip(tissue, 0, 255).astype(np.uint8)
    assert detect_fov([frame]).all()
    grey = frame[..., 0].copy()
    grey[0, :3] = 0  # a few dark pixels at the edge are below min_outside_fraction: still no surround
    assert FovEstimator().update(grey).all()


def test_online_equals_offline_and_the_mask_only_grows():
    # The lit circle widens over time (a camera lighting more of the view): the mask follows it, never shrinks.
    frames = [scope_frame(t, radius=60.0 + 6.0 * t) for t in range(6)]
    est = FovEstimator()
    previous = None
    for k, frame in enumerate(frames, start=1):
        online = est.update(frame).copy()
        np.testing.assert_array_equal(online, detect_fov(frames[:k]))
        assert est.frames == k
        if previous is not None:
            assert (online >= previous).all() and online.sum() > previous.sum()
        previous = online
    # A darker frame later (the light dimmed) takes nothing away.
    est.update((frames[0] // 4).astype(np.uint8))
    np.testing.assert_array_equal(est.mask, previous)


def test_bad_input_is_a_clear_error():
    est = FovEstimator()
    with pytest.raises(ValueError, match="no frame seen yet"):
        _ = est.mask
    with pytest.raises(ValueError, match="uint8"):
        est.update(np.zeros((H, W, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        est.update(np.zeros((H, W, 4), np.uint8))
    est.update(np.zeros((H, W, 3), np.uint8))
    with pytest.raises(ValueError, match="frame 1"):
        est.update(np.zeros((H + 1, W, 3), np.uint8))
    with pytest.raises(ValueError, match="no frames"):
        detect_fov([])
    for bad in ({"blur_px": 4}, {"dark_dn": 300.0}, {"margin_px": -1}, {"min_outside_fraction": 1.0}):
        with pytest.raises(ValueError, match=f"FovParams.{next(iter(bad))}"):
            FovParams(**bad)


def test_a_video_too_dark_to_tell_is_all_inside_with_one_warning(caplog):
    # under dark_dn everywhere (but not blank: noisy levels 0-20): no view can be told from a surround
    dim = np.random.default_rng(0).integers(0, 21, (H, W, 3), dtype=np.uint8)
    est = FovEstimator()
    for _ in range(3):
        mask = est.update(dim)
    assert mask.all()
    assert caplog.text.count("taking the whole frame as inside") == 1
    with pytest.raises(ValueError, match="min_inside_fraction"):
        FovParams(min_inside_fraction=1.0)


def test_the_mask_is_recomputed_only_when_a_pixel_crosses_dark_dn(monkeypatch):
    import endo3r.backends.fov as fov

    calls = []
    real = fov._inside
    monkeypatch.setattr(fov, "_inside", lambda dark, p: calls.append(1) or real(dark, p))
    est = FovEstimator()
    frame = scope_frame(0)
    masks = [est.update(frame) for _ in range(5)]  # the same frame again: the dark set never changes
    assert len(calls) == 1 and all(np.array_equal(m, masks[0]) for m in masks)
    est.update(scope_frame(1, radius=R + 10))  # a wider view lights pixels: recomputed
    assert len(calls) == 2


def test_blank_frames_are_skipped_so_a_flash_does_not_light_the_surround():
    frames = [scope_frame(i) for i in range(4)]
    want = detect_fov(frames)
    assert not want.all()  # the test needs a surround
    white = np.full_like(frames[0], 255)  # a saturating flash: brighter than dark_dn everywhere
    blue = np.zeros_like(frames[0])
    blue[..., 2] = 200  # a no-signal screen
    est = FovEstimator()
    assert est.update(white).all()  # nothing seen yet: every pixel, and the flash leaves no trace
    masks = [est.update(f) for f in (frames[0], frames[1], white, blue, frames[2], frames[3])]
    np.testing.assert_array_equal(masks[2], masks[1])  # a blank frame keeps the mask as it stood
    np.testing.assert_array_equal(masks[-1], want)
    assert est.frames == 4 and est.blank_frames == 3
    # with the check off, the one flash makes every pixel inside for the rest of the video
    assert detect_fov([*frames[:2], white, *frames[2:]], FovParams(blank_spread_dn=0)).all()
    only_blank = detect_fov([white, blue])
    assert only_blank.shape == white.shape[:2] and only_blank.all()
    with pytest.raises(ValueError, match="blank_spread_dn"):
        FovParams(blank_spread_dn=-1)
