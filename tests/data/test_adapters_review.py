"""Regression tests from a review of the raw-dataset adapters against their public layouts: hidden files beside the
data (macOS `._*` resource forks, `.DS_Store`), one corrupt video among many, numeric frame order, C3VD's two
colour-file namings, and EndoVis17's 1920x1080 video frames around the 1280x1024 camera image."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from _clips import T, psnr
from test_adapters import write_colmap

from endo3r.data import open_dataset
from endo3r.data._common import natural_key
from endo3r.data.layouts import write_layout
from endo3r.data.schema import BrokenSequence, DataError

# What macOS writes beside every file it copies to a non-HFS drive: not an image, not a video.
RESOURCE_FORK = b"\x00\x05\x16\x07\x00\x02\x00\x00Mac OS X        " + bytes(64)


def test_natural_key_orders_digit_runs_as_numbers():
    names = ["frame_10.png", "frame_2.png", "frame_1.png", "a/frame_100.png", "a/frame_20.png"]
    assert sorted(names, key=natural_key) == [
        "a/frame_20.png",
        "a/frame_100.png",
        "frame_1.png",
        "frame_2.png",
        "frame_10.png",
    ]


def test_stereomis_ignores_resource_fork_of_the_video(clip, tmp_path):
    seq_dir = write_layout(clip, "stereomis", tmp_path, index=1)
    (seq_dir / "._video.mp4").write_bytes(RESOURCE_FORK)
    (seq_dir / ".DS_Store").write_bytes(b"\x00\x00\x00\x01Bud1")
    (seq,) = open_dataset("stereomis", tmp_path, {})
    assert not isinstance(seq, BrokenSequence), getattr(seq, "error", None)
    assert seq.video.name == "video.mp4" and len(seq) == T
    first = next(seq.frames())
    assert psnr(first.image, clip.left[0]) > 30
    # Hidden files are not part of the fingerprint: a file browser rewriting them must not make caches stale.
    assert all(not p.name.startswith(".") for p in seq.files())


@pytest.mark.parametrize("adapter", ["cholec80", "autolaparo"])
def test_mono_skips_hidden_files_and_isolates_a_corrupt_video(clip, tmp_path, adapter):
    write_layout(clip, "mono", tmp_path, index=1)
    videos = tmp_path / "videos"
    (videos / "._video01.mp4").write_bytes(RESOURCE_FORK)
    (videos / "video02.mp4").write_bytes(b"not an mp4 at all")
    seqs = open_dataset(adapter, tmp_path, {})
    assert [s.id for s in seqs] == ["video01", "video02"]
    good, bad = seqs
    assert len(good) == T and sum(1 for _ in good.frames()) == T
    assert isinstance(bad, BrokenSequence)
    with pytest.raises(DataError, match=r"video02\.mp4: cannot open video"):
        next(bad.frames())


def test_hamlyn_ignores_resource_forks_of_images(clip_rect, tmp_path):
    seq_dir = write_layout(clip_rect, "hamlyn", tmp_path, index=3)
    for sub in ("image01", "image02"):
        (seq_dir / sub / "._0000000000.jpg").write_bytes(RESOURCE_FORK)
    (seq_dir / ".DS_Store").write_bytes(b"\x00\x00\x00\x01Bud1")
    (seq,) = open_dataset("hamlyn", tmp_path, {})
    assert len(seq) == T
    frames = list(seq.frames())
    assert [f.index for f in frames] == list(range(T))
    assert psnr(frames[0].image, clip_rect.left[0]) > 30
    assert all(not p.name.startswith(".") for p in seq.files())


def test_hamlyn_image_ext_option_is_case_insensitive(clip_rect, tmp_path):
    seq_dir = write_layout(clip_rect, "hamlyn", tmp_path, index=1)
    for sub in ("image01", "image02"):
        for p in (seq_dir / sub).glob("*.jpg"):
            p.rename(p.with_suffix(".JPG"))
    (seq,) = open_dataset("hamlyn", tmp_path, {"image_ext": ".JPG"})
    assert len(seq) == T
    assert psnr(next(seq.frames()).image, clip_rect.left[0]) > 30


def test_c3vd_zero_padded_colour_names_are_detected(clip, tmp_path):
    seq_dir = write_layout(clip, "c3vd", tmp_path, index=1)
    (seq_ref,) = open_dataset("c3vd", tmp_path, {})
    reference = [f.image for f in seq_ref.frames()]
    for t in range(T):
        (seq_dir / f"{t}_color.png").rename(seq_dir / f"{t:04d}_color.png")
    (seq,) = open_dataset("c3vd", tmp_path, {})
    assert not isinstance(seq, BrokenSequence), getattr(seq, "error", None)
    assert [p.name for p in seq.color] == [f"{t:04d}_color.png" for t in range(T)]
    for f in seq.frames():
        np.testing.assert_array_equal(f.image, reference[f.index])
    # An explicit pattern still wins, and a wrong one names the missing file.
    (seq,) = open_dataset("c3vd", tmp_path, {"color_pattern": "{i}_color.png"})
    with pytest.raises(DataError, match=r"0_color\.png: missing colour image of frame 0"):
        next(seq.frames())


def test_endomapper_frames_follow_numeric_order_of_unpadded_names(clip, tmp_path):
    # Unpadded numbers: as text, frame_10 sorts before frame_5.
    names = [f"frame_{5 * t}.png" for t in range(T)]
    write_colmap(clip, tmp_path / "seq_b", names=names)
    (seq,) = open_dataset("endomapper", tmp_path, {})
    assert seq.meta["image_names"] == names
    for f in seq.frames():
        np.testing.assert_array_equal(f.image, clip.left[f.index])
        np.testing.assert_allclose(f.T_wc, clip.T_wc[f.index], atol=1e-6)


def _endovis_calibration(path: Path, size: tuple[int, int], K: np.ndarray) -> None:
    fmt = lambda a: " ".join(repr(float(v)) for v in a)  # noqa: E731
    lines = [f"width: {size[0]}", f"height: {size[1]}"]
    for cam in (0, 1):
        lines += [
            f"Camera-{cam}-F: {fmt([K[0, 0], K[1, 1]])}",
            f"Camera-{cam}-C: {fmt([K[0, 2], K[1, 2]])}",
            f"Camera-{cam}-K: 0 0 0 0 0",
        ]
    lines += ["Extrinsic-Omega: 0 0 0", "Extrinsic-T: -4.4 0 0 // mm"]
    path.write_text("\n".join(lines) + "\n")


def _camera_image(seed: int) -> np.ndarray:
    """A 1280x1024 RGB image that compresses well (smooth ramps plus a few blocks) and is unique per seed."""
    y, x = np.mgrid[0:1024, 0:1280]
    img = np.stack([(x // 5) % 256, (y // 4) % 256, ((x + y) // 9 + 40 * seed) % 256], axis=-1).astype(np.uint8)
    img[100 + seed * 50 : 200 + seed * 50, 300:400] = (255, 0, 128)
    return img


@pytest.mark.parametrize("uncropped_calibration", [False, True])
def test_endovis17_default_crop_takes_the_camera_image_out_of_video_frames(tmp_path, uncropped_calibration):
    seq_dir = tmp_path / "instrument_dataset_1"
    for side in ("left_frames", "right_frames"):
        (seq_dir / side).mkdir(parents=True)
    inner = [_camera_image(0), _camera_image(1)]
    for t, img in enumerate(inner):
        canvas = np.zeros((1080, 1920, 3), np.uint8)
        canvas[28 : 28 + 1024, 320 : 320 + 1280] = img
        for side in ("left_frames", "right_frames"):
            cv2.imwrite(str(seq_dir / side / f"frame{t:03d}.png"), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
    K_cam = np.array([[1035.0, 0.0, 640.5], [0.0, 1034.0, 511.5], [0.0, 0.0, 1.0]])
    if uncropped_calibration:
        K_file = K_cam + np.array([[0, 0, 320.0], [0, 0, 28.0], [0, 0, 0]])
        _endovis_calibration(seq_dir / "camera_calibration.txt", (1920, 1080), K_file)
    else:
        _endovis_calibration(seq_dir / "camera_calibration.txt", (1280, 1024), K_cam)

    (seq,) = open_dataset("endovis17", tmp_path, {})
    assert not isinstance(seq, BrokenSequence), getattr(seq, "error", None)
    assert seq.stereo.image_size == (1280, 1024)
    for f in seq.frames():
        np.testing.assert_array_equal(f.image, inner[f.index])
        np.testing.assert_array_equal(f.image_right, inner[f.index])
        np.testing.assert_allclose(f.K, K_cam)

    # A release that already ships the 1280x1024 camera images reads the same with the same defaults.
    for t, img in enumerate(inner):
        for side in ("left_frames", "right_frames"):
            cv2.imwrite(str(seq_dir / side / f"frame{t:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    (seq,) = open_dataset("endovis17", tmp_path, {})
    for f in seq.frames():
        np.testing.assert_array_equal(f.image, inner[f.index])
        np.testing.assert_allclose(f.K, K_cam)

    # Frames smaller than the default crop (a downscaled copy): the error names the crop and how to change it.
    small = np.zeros((512, 640, 3), np.uint8)
    for side in ("left_frames", "right_frames"):
        cv2.imwrite(str(seq_dir / side / "frame000.png"), small)
    (seq,) = open_dataset("endovis17", tmp_path, {})
    with pytest.raises(DataError, match=r"frame000\.png \(frame 0\): image 640x512 too small.*source\.options\.crop"):
        next(seq.frames())


def test_endovis_ignores_hidden_frame_files_and_rejects_an_unmatched_calibration(clip, tmp_path):
    from test_adapters import write_endovis

    write_endovis(clip, tmp_path / "seq_2")
    for side in ("left_frames", "right_frames"):
        (tmp_path / "seq_2" / side / "._frame000.png").write_bytes(RESOURCE_FORK)
    (seq,) = open_dataset("endovis18", tmp_path, {})
    assert len(seq) == T
    for f in seq.frames():
        np.testing.assert_array_equal(f.image, clip.left[f.index])

    # A calibration that is neither the crop's size nor a frame containing the crop: told at listing.
    (tmp_path / "seq_2").rename(tmp_path / "instrument_dataset_2")
    (seq,) = open_dataset("endovis17", tmp_path, {})
    with pytest.raises(DataError, match=r"camera_calibration\.txt: calibration is for 128x96 images.*crop"):
        next(seq.frames())


def test_c3vd_calibration_in_the_dataset_root_is_fingerprinted(clip, tmp_path):
    seq_dir = write_layout(clip, "c3vd", tmp_path, index=1)
    (seq_dir / "calibration.ini").rename(tmp_path / "calibration.ini")
    (seq,) = open_dataset("c3vd", tmp_path, {})
    assert seq.omni is not None
    files = seq.files()
    # The stage engine's raw fingerprint comes from files(): editing the shared calibration must make caches stale.
    assert tmp_path / "calibration.ini" in files
    assert seq_dir / "pose.txt" in files and files == sorted(files)
    # With K from the options no calibration file is read, and none is listed.
    (seq,) = open_dataset("c3vd", tmp_path, {"K": [100.0, 100.0, 64.0, 48.0]})
    assert tmp_path / "calibration.ini" not in seq.files()


def _rewrite_groundtruth(path: Path, edit) -> None:
    lines = path.read_text().splitlines()
    rows = [ln.split() for ln in lines if ln and not ln.startswith("#")]
    path.write_text("\n".join(" ".join(r) for r in edit(rows)) + "\n")


def test_stereomis_timestamp_unit_and_order(clip, tmp_path):
    seq_dir = write_layout(clip, "stereomis", tmp_path, index=1)
    gt = seq_dir / "groundtruth.txt"
    # Integer nanoseconds instead of TUM's seconds.
    _rewrite_groundtruth(gt, lambda rows: [[str(int(round(float(r[0]) * 1e9))), *r[1:]] for r in rows])
    (seq,) = open_dataset("stereomis", tmp_path, {"timestamp_scale_s": 1e-9})
    expected = np.asarray(clip.timestamps) - clip.timestamps[0]
    np.testing.assert_allclose(seq.timestamps, expected, atol=1e-6)
    # Lines out of time order would pair poses with the wrong frames: refused, naming the file and pose.
    _rewrite_groundtruth(gt, lambda rows: [rows[0], rows[2], rows[1], *rows[3:]])
    (seq,) = open_dataset("stereomis", tmp_path, {"timestamp_scale_s": 1e-9})
    with pytest.raises(DataError, match=r"groundtruth\.txt: timestamp .* of pose 2 is not later"):
        next(seq.frames())


def test_dataset_images_ignore_an_exif_orientation_tag(tmp_path):
    """A JPEG tagged 'rotate 90' is read as stored: the dataset's K refers to the sensor raster, not the view."""
    from endo3r.data._common import read_image_rgb

    Image = pytest.importorskip("PIL.Image")  # pillow comes with the dev extras (matplotlib)

    rgb = np.zeros((16, 32, 3), np.uint8)
    rgb[:, :16] = (250, 10, 10)  # left half red, right half blue: a rotation would be visible
    rgb[:, 16:] = (10, 10, 250)
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: rotate 90 CW to display
    Image.fromarray(rgb).save(tmp_path / "f.jpg", quality=95, exif=exif.tobytes())
    out = read_image_rgb(tmp_path / "f.jpg")
    assert out.shape == (16, 32, 3)
    assert out[:, :12, 0].mean() > 200 and out[:, 20:, 2].mean() > 200  # JPEG blurs only the colour edge


def test_a_truncated_dataset_jpeg_is_a_data_error_naming_its_frame(tmp_path):
    # OpenCV decodes a JPEG cut short with grey rows and no error: training would take them as tissue
    from endo3r.data._common import read_image_rgb

    rgb = np.random.default_rng(3).integers(0, 255, (32, 40, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "f.jpg"), rgb)
    data = (tmp_path / "f.jpg").read_bytes()
    (tmp_path / "f.jpg").write_bytes(data[: len(data) // 2])
    assert cv2.imread(str(tmp_path / "f.jpg")) is not None  # why the check exists
    with pytest.raises(DataError, match=re.escape(f"{tmp_path / 'f.jpg'} (frame 7): truncated (the JPEG ends")):
        read_image_rgb(tmp_path / "f.jpg", 7)


def test_mono_video_whose_container_overstates_its_count_by_a_little(clip, tmp_path, monkeypatch, caplog):
    """A container stating 3 frames more than decode (within count_slack) ends where decoding ends, warned; 10 more
    is a truncated video, and count_slack=0 restores the strict check."""
    import dataclasses

    import endo3r.data._video as video

    write_layout(clip, "mono", tmp_path, index=1)
    real = video.video_info

    def overstated(extra):
        return lambda path: dataclasses.replace(real(path), n_frames=real(path).n_frames + extra)

    monkeypatch.setattr(video, "video_info", overstated(3))
    (seq,) = open_dataset("cholec80", tmp_path, {})
    assert len(seq) == T + 3  # the container's word: an upper bound
    frames = list(seq.frames())
    assert [f.index for f in frames] == list(range(T)) and psnr(frames[-1].image, clip.left[-1]) > 30
    assert f"states {T + 3} frames but decoding ends after {T}" in caplog.text
    (strict,) = open_dataset("cholec80", tmp_path, {"count_slack": 0})
    with pytest.raises(DataError, match=rf"video01\.mp4: frame {T}: cannot decode"):
        list(strict.frames())
    monkeypatch.setattr(video, "video_info", overstated(10))
    (seq,) = open_dataset("cholec80", tmp_path, {})
    with pytest.raises(DataError, match=rf"frame {T}: cannot decode .*expected {T + 10} frames"):
        list(seq.frames())
    with pytest.raises(ValueError, match="count_slack: expected >= 0"):
        open_dataset("cholec80", tmp_path, {"count_slack": -1})
