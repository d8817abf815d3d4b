"""The pre-model scan of an image folder (`FrameSource.open_error`) refuses what would fail a reconstruction only
after the model loaded: a frame of another size (found mid-run, after the frames before it were reconstructed) and a
folder of one frame; it warns about an un-numbered image among numbered ones (read as a frame wherever its name
sorts), and `fit_image` warns about frames enlarged far beyond their own detail."""

import logging

import cv2
import numpy as np
import pytest
from PIL import Image

from endo3r.frames import MAX_UPSCALE, fit_image, open_frames, upscale_factor


def _png(path, w, h, value=90):
    cv2.imwrite(str(path), np.full((h, w, 3), value, np.uint8))


def test_a_frame_of_another_size_is_refused_naming_it_and_the_first_size(tmp_path):
    for i in range(6):
        _png(tmp_path / f"{i:06d}.png", 80 if i < 3 else 160, 64 if i < 3 else 128)
    error = open_frames(tmp_path).open_error()
    assert isinstance(error, ValueError)
    assert "000003.png (frame 3) is 160x128, 000000.png (frame 0) 80x64" in str(error)


def test_a_size_the_exif_orientation_turns_back_is_not_refused(tmp_path):
    _png(tmp_path / "000000.png", 80, 64)
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees on display: stored 64 wide, 80 high; decoded 80x64
    Image.new("RGB", (64, 80), (90, 90, 90)).save(tmp_path / "000001.jpg", exif=exif)
    assert cv2.imread(str(tmp_path / "000001.jpg")).shape[:2] == (64, 80)  # what a run decodes
    assert open_frames(tmp_path).open_error() is None


def test_a_size_past_max_frames_is_not_looked_at(tmp_path):
    for i in range(4):
        _png(tmp_path / f"{i}.png", 80 if i < 3 else 40, 64 if i < 3 else 32)
    assert open_frames(tmp_path).open_error(max_frames=3) is None
    assert "3.png (frame 3) is 40x32" in str(open_frames(tmp_path).open_error())


def test_a_one_frame_folder_is_refused_before_the_model_loads(tmp_path):
    _png(tmp_path / "000000.png", 80, 64)
    error = open_frames(tmp_path).open_error()
    assert str(error) == f"{tmp_path}: needs at least 2 frames to reconstruct (the folder holds 1: 000000.png)"
    _png(tmp_path / "000001.png", 80, 64)
    assert open_frames(tmp_path).open_error() is None
    error = open_frames(tmp_path, stride=2).open_error()
    assert str(error).endswith("needs at least 2 frames to reconstruct (stride=2 kept 1 of its 2 frames)")
    assert open_frames(tmp_path).open_error(min_frames=3) is not None


def test_an_unnumbered_image_among_numbered_ones_is_warned_about(tmp_path, caplog):
    for name in ("frame_0.png", "frame_5.png", "frame_10.png", "zzz.png"):
        _png(tmp_path / name, 80, 64)
    with caplog.at_level(logging.WARNING, logger="endo3r.frames"):
        assert open_frames(tmp_path).open_error() is None
    assert "zzz.png (read as frame 3) not numbered like the other frames (frame_0.png .." in caplog.text
    caplog.clear()
    other = tmp_path / "unnumbered"
    other.mkdir()
    for name in ("a.png", "b.png"):  # none numbered: name order is the only order there is
        _png(other / name, 80, 64)
    with caplog.at_level(logging.WARNING, logger="endo3r.frames"):
        assert open_frames(other).open_error() is None
    assert caplog.text == ""


def test_upscale_factor_is_the_least_enlarged_axis_after_the_crop():
    assert upscale_factor((6, 8), (64, 80)) == pytest.approx(10.0)  # crop 8x6 (width 7.5 rounds to 8)
    assert upscale_factor((64, 80), (64, 80)) == 1.0
    assert upscale_factor((256, 320), (64, 80)) == 0.25
    assert upscale_factor((32, 80), (64, 80)) == pytest.approx(2.0)  # too wide: crop 40x32, x2 both ways


def test_a_first_frame_enlarged_past_max_upscale_is_warned_about_once(caplog):
    small = np.zeros((6, 8, 3), np.uint8)
    with caplog.at_level(logging.WARNING, logger="endo3r.frames"):
        assert fit_image(small, (64, 80), 0).shape == (64, 80, 3)
        fit_image(small, (64, 80), 1)  # a later frame of the same stream: no second warning
    assert caplog.text.count("enlarged 10.0x") == 1
    assert "the 8x6 frames are enlarged 10.0x to the model's 80x64" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="endo3r.frames"):
        fit_image(np.zeros((32, 40, 3), np.uint8), (64, 80), 0)  # exactly MAX_UPSCALE: not past it
    assert MAX_UPSCALE == 2.0 and caplog.text == ""


def _turned_jpg(path, w, h, orientation):
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.new("RGB", (w, h), (90, 90, 90)).save(path, exif=exif)


def test_a_same_size_frame_its_exif_orientation_turns_is_refused_before_the_run(tmp_path):
    for i in range(3):
        _png(tmp_path / f"{i:06d}.png", 80, 64)
    _turned_jpg(tmp_path / "000003.jpg", 80, 64, 6)  # stored 80x64 like the others; decoded 64x80
    assert cv2.imread(str(tmp_path / "000003.jpg")).shape[:2] == (80, 64)  # what the run would meet
    error = open_frames(tmp_path).open_error()
    assert isinstance(error, ValueError)
    assert "000003.jpg (frame 3) is 64x80, 000000.png (frame 0) 80x64" in str(error)
    assert "000003.jpg is stored 80x64; its EXIF orientation tag rotates it to 64x80" in str(error)
    _turned_jpg(tmp_path / "000003.jpg", 80, 64, 3)  # a half turn keeps the size
    assert open_frames(tmp_path).open_error() is None


def test_the_scan_decodes_no_image(tmp_path, monkeypatch):
    def no_decode(*args, **kwargs):
        raise AssertionError("the scan decoded an image")

    same, other = tmp_path / "same", tmp_path / "other"
    for folder in (same, other):
        folder.mkdir()
        for i in range(3):
            _png(folder / f"{i}.png", 80, 64)
    _turned_jpg(same / "3.jpg", 80, 64, 1)
    _turned_jpg(same / "4.jpg", 64, 80, 8)  # turned back to 80x64, from its header alone
    _turned_jpg(other / "3.jpg", 80, 64, 6)  # refused, its orientation note said, from headers only too
    monkeypatch.setattr(cv2, "imread", no_decode)
    monkeypatch.setattr(cv2, "imdecode", no_decode)
    monkeypatch.setattr(Image.Image, "load", no_decode)  # Pillow's PNG getexif() would decode the pixels
    assert open_frames(same).open_error() is None
    assert "rotates it to 64x80" in str(open_frames(other).open_error())


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda p: p.write_bytes(b""), "000001.png: is empty (0 bytes"),
        (lambda p: p.mkdir(), "000001.png: is a folder, not an image"),
        (lambda p: p.symlink_to(p.parent / "gone.png"), "000001.png: a dangling link (to "),
        (lambda p: p.write_bytes(b"not an image at all"), "000001.png: not a readable image (its first bytes"),
    ],
)
def test_an_entry_that_is_no_image_is_named_for_what_it_is(tmp_path, make, words):
    _png(tmp_path / "000000.png", 80, 64)
    make(tmp_path / "000001.png")
    _png(tmp_path / "000002.png", 80, 64)
    error = open_frames(tmp_path).open_error()
    assert isinstance(error, ValueError)
    assert words in str(error) and str(error).endswith(f"move it out of the folder {tmp_path}")
