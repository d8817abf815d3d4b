"""What `python -m endo3r.reconstruct` does with the inputs users have: stereo frames (view=), every n-th frame
(stride=), truncated videos, 16-bit PNGs of 10..16-bit data, stray / rotated / corrupt folder images, intrinsics of
another resolution, bad max_frames, and an input inside out=.

Frame-level tests need no model; the few end-to-end runs use the tiny random model on 64x80 frames.
"""

from __future__ import annotations

import logging
import os

import cv2
import numpy as np
import pytest
import torch

import endo3r.reconstruct as reconstruct
from endo3r.data.schema import DataError
from endo3r.frames import fit_image, open_frames
from endo3r.options import ReconstructorOptions, load_model

H, W = 64, 80
ARGS = ["random_init=true", "model=tiny", "policy=spann3r", "flow=null", "preview=false", "fov=false"]
PNP = "pnp={backend: opencv, max_points: 200, ransac_iters: 20}"


def _images(n: int, h: int = H, w: int = W, seed: int = 0) -> list[np.ndarray]:
    """RGB uint8 frames, smooth enough that MJPG keeps them within a few DN."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        small = rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8)
        out.append(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC))
    return out


def _folder(path, images, name="{i}.png", dtype_scale=None):
    path.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(images):
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        if dtype_scale is not None:  # 16-bit data of a given range
            bgr = np.round(bgr.astype(np.float64) * dtype_scale).astype(np.uint16)
        cv2.imwrite(str(path / name.format(i=i)), bgr)
    return path


def _video(path, images, fps=10.0):
    h, w = images[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    for img in images:
        vw.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    vw.release()
    return path


def _exif_jpeg(path, rgb: np.ndarray, orientation: int) -> None:
    """A JPEG whose APP1 segment holds a one-entry TIFF IFD: tag 0x0112 (Orientation), type SHORT, count 1."""
    jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
    entry = (0x0112).to_bytes(2, "little") + (3).to_bytes(2, "little") + (1).to_bytes(4, "little")
    entry += orientation.to_bytes(2, "little") + bytes(2)
    tiff = b"II*\x00" + (8).to_bytes(4, "little") + (1).to_bytes(2, "little") + entry + bytes(4)
    app1 = b"Exif\x00\x00" + tiff
    path.write_bytes(jpeg[:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + jpeg[2:])


# ---- view= -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("stack, views", [(np.vstack, ("top", "bottom")), (np.hstack, ("left", "right"))])
def test_view_yields_one_half_of_a_stereo_frame(tmp_path, stack, views):
    first, second = _images(2, seed=1), _images(2, seed=2)
    folder = _folder(tmp_path / "pairs", [stack([a, b]) for a, b in zip(first, second)])
    for view, want in zip(views, (first, second)):
        got = list(open_frames(folder, view=view))
        assert len(got) == 2
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
    assert list(open_frames(folder))[0].shape == stack([first[0], second[0]]).shape  # full: as before


def test_view_of_a_stacked_video_and_bad_views(tmp_path):
    top, bottom = _images(3, seed=3), _images(3, seed=4)
    video = _video(tmp_path / "stereo.avi", [np.vstack([a, b]) for a, b in zip(top, bottom)])
    got, full = list(open_frames(video, view="bottom")), list(open_frames(video))
    assert len(got) == 3 and got[0].shape == (H, W, 3)
    for g, f in zip(got, full):  # the lower rows of the decoded frame, nothing else done to them
        np.testing.assert_array_equal(g, f[H:])
    assert np.abs(got[1].astype(float) - bottom[1]).mean() < np.abs(got[1].astype(float) - top[1]).mean() / 4
    odd = _folder(tmp_path / "odd", [np.zeros((H + 1, W, 3), np.uint8)] * 2)
    with pytest.raises(DataError, match=r"0\.png: frame 0: stacked stereo frame has odd height 65"):
        list(open_frames(odd, view="top"))
    with pytest.raises(ValueError, match=r"view='middle': expected one of full, top, bottom, left, right"):
        open_frames(video, view="middle")


def test_a_crop_that_keeps_half_the_frame_is_warned_about_naming_view(tmp_path, caplog):
    torch.set_num_threads(1)
    model = load_model(ReconstructorOptions(model="tiny", random_init=True), "test")
    rec = reconstruct.Reconstructor(model, "spann3r", flow=None, fov=False)
    with caplog.at_level(logging.WARNING, logger="endo3r.reconstruct"):
        rec.step(np.vstack(_images(2)))  # 128x80 for a 64x80 model: half the rows go
    assert "keeps only 50% of it" in caplog.text and "view=top|bottom|left|right" in caplog.text
    assert "if view= was given, check it" in caplog.text  # the frame may be a view already, cut the wrong way
    caplog.clear()
    rec.reset()
    with caplog.at_level(logging.WARNING, logger="endo3r.reconstruct"):
        rec.step(cv2.resize(_images(1)[0], (100, 64)))  # 80% kept: no warning
    assert "keeps only" not in caplog.text


# ---- stride= -----------------------------------------------------------------------------------------------


def test_stride_keeps_every_nth_frame_of_a_folder_and_a_video(tmp_path):
    images = _images(7, seed=5)
    folder = _folder(tmp_path / "frames", images, name="f{i}.png")
    src = open_frames(folder, stride=3)
    assert src.count == 3 and src.source_count == 7
    got = list(src)
    assert len(got) == 3 and all(np.array_equal(g, images[j]) for g, j in zip(got, (0, 3, 6)))
    assert src.frame_file(1).name == "f3.png" and src.describe(2) == "f6.png (frame 2)"
    video = _video(tmp_path / "clip.avi", images)
    every = list(open_frames(video))
    src = open_frames(video, stride=3)
    assert src.count == 3
    got = list(src)
    assert len(got) == 3 and all(np.array_equal(g, every[j]) for g, j in zip(got, (0, 3, 6)))
    assert src.frames_read == 7 and src.ended and src.describe(2) == "frame 2 (source frame 6)"
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match=r"stride=.*expected an integer >= 1"):
            open_frames(video, stride=bad)


def test_reconstruct_stride_timestamps_and_frames(tmp_path):
    torch.set_num_threads(1)
    video = _video(tmp_path / "clip.avi", _images(5, seed=6), fps=10.0)
    out = tmp_path / "out"
    meta = reconstruct.main([f"input={video}", f"out={out}", "stride=2", "images=false", *ARGS, PNP])
    assert meta["frames"] == 3  # source frames 0, 2, 4
    times = np.loadtxt(out / "trajectory.txt")[:, 0]
    np.testing.assert_allclose(times, np.arange(3) * 2 / 10.0, atol=1e-6)  # index * stride / fps


def test_reconstruct_view_feeds_the_chosen_half(tmp_path):
    torch.set_num_threads(1)
    left, right = _images(2, seed=7), _images(2, seed=8)
    folder = _folder(tmp_path / "sbs", [np.hstack([a, b]) for a, b in zip(left, right)])
    out = tmp_path / "out"
    reconstruct.main([f"input={folder}", f"out={out}", "view=right", *ARGS, PNP])
    seen = cv2.cvtColor(cv2.imread(str(out / "images" / "000001.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(seen, fit_image(right[1], (H, W)))
    with pytest.raises(ValueError, match=r"view='up': expected one of"):
        reconstruct.main([f"input={folder}", f"out={tmp_path / 'o2'}", "view=up", *ARGS])


# ---- truncated videos --------------------------------------------------------------------------------------


def test_a_truncated_video_is_warned_about_with_both_counts(tmp_path, caplog):
    full = _video(tmp_path / "full.avi", _images(20, seed=9))
    cut = tmp_path / "cut.avi"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with caplog.at_level(logging.WARNING, logger="endo3r.frames"):
        src = open_frames(cut)
        assert src.source_count == 20  # the header still says 20
        n = len(list(src))
    assert 0 < n < 18 and src.frames_read == n and src.frames_declared == 20
    assert f"decoded {n} of the 20 frames its container declares: the file may be truncated" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="endo3r.frames"):
        assert len(list(open_frames(full))) == 20
        for i, _ in enumerate(open_frames(cut)):  # a caller stopping early is not truncation
            if i == 2:
                break
    assert "truncated" not in caplog.text


# ---- 16-bit PNGs -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bits", [10, 12, 14, 16])
def test_16_bit_pngs_are_scaled_by_their_detected_bit_depth(tmp_path, bits, caplog):
    images = _images(3, seed=10)
    top = (1 << bits) - 1
    folder = _folder(tmp_path / "deep", images, dtype_scale=top / 255)  # 255 -> the depth's maximum
    with caplog.at_level(logging.INFO, logger="endo3r.frames"):
        src = open_frames(folder)
        got = list(src)
    assert src.bit_depth == bits and f"holding {bits}-bit data" in caplog.text
    for g, w in zip(got, images):  # the 8-bit frames back, exactly: one scale for the whole folder
        np.testing.assert_array_equal(g, w)


def test_a_later_16_bit_frame_beyond_the_detected_depth_clips_with_a_warning(tmp_path, caplog):
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i in range(5):  # grey, 12-bit, but for 1.png: not one of the sampled first, middle and last files
        cv2.imwrite(str(folder / f"{i}.png"), np.full((H, W), 8190 if i == 1 else 4000, np.uint16))
    with caplog.at_level(logging.WARNING, logger="endo3r.frames"):
        first, second, *_ = list(open_frames(folder))
    assert first.shape == (H, W, 3) and int(first[0, 0, 0]) == round(4000 * 255 / 4095)
    assert int(second[0, 0, 0]) == 255 and "1.png has values up to 8190, beyond the 12-bit range" in caplog.text


def test_a_dark_first_16_bit_frame_does_not_set_the_folder_bit_depth(tmp_path, caplog):
    images = _images(5, seed=12)
    folder = _folder(tmp_path / "deep", images, dtype_scale=65535 / 255)  # 16-bit data, full range
    dark = np.round(cv2.cvtColor(images[0], cv2.COLOR_RGB2BGR) * (650 / 255)).astype(np.uint16)
    cv2.imwrite(str(folder / "0.png"), dark)  # the scope not yet inside: a peak of 10-bit data
    with caplog.at_level(logging.INFO, logger="endo3r.frames"):
        src = open_frames(folder)
        got = list(src)
    assert src.bit_depth == 16 and "holding 16-bit data" in caplog.text
    assert all(name in caplog.text for name in ("0.png", "2.png", "4.png"))  # first, middle and last sampled
    for g, w in zip(got[1:], images[1:]):  # the normally exposed frames come back exactly, not saturated
        np.testing.assert_array_equal(g, w)
    assert "clip" not in caplog.text


# ---- folder errors name the file ---------------------------------------------------------------------------


def test_a_stray_thumbnail_is_named_by_its_file(tmp_path):
    folder = _folder(tmp_path / "frames", _images(3, seed=11), name="{i}.png")
    (folder / "0.png").rename(folder / "3.png")  # numbering 1..3 on disk
    cv2.imwrite(str(folder / "cover.jpg"), np.full((30, 40, 3), 90, np.uint8))
    src = open_frames(folder)
    msg = src.size_error(3, (30, 40), (H, W))
    assert msg.startswith(f"{folder}: cover.jpg (frame 3) is 40x30, 1.png (frame 0) 80x64")
    assert "cover.jpg is not numbered like the frames" in msg and "split the folder" in msg


def test_an_exif_rotated_frame_is_named_with_its_orientation(tmp_path):
    folder = tmp_path / "jpgs"
    folder.mkdir()
    images = _images(3, seed=12)
    for i, img in enumerate(images):
        _exif_jpeg(folder / f"{i}.jpg", img, 6 if i == 2 else 1)
    got = list(open_frames(folder))
    assert [g.shape[:2] for g in got] == [(H, W), (H, W), (W, H)]  # OpenCV turns 2.jpg by its tag
    msg = open_frames(folder).size_error(2, (W, H), (H, W))
    assert "2.jpg (frame 2) is 64x80" in msg and "2.jpg is stored 80x64; its EXIF orientation tag rotates it" in msg


def test_reconstruct_names_the_odd_file_and_a_corrupt_one(tmp_path):
    torch.set_num_threads(1)
    folder = _folder(tmp_path / "frames", _images(3, seed=13), name="{i:04d}.png")
    cv2.imwrite(str(folder / "0001.png"), np.zeros((32, 40, 3), np.uint8))
    with pytest.raises(ValueError, match=r"frames: 0001\.png \(frame 1\) is 40x32, 0000\.png \(frame 0\) 80x64"):
        reconstruct.main([f"input={folder}", f"out={tmp_path / 'out'}", *ARGS, PNP])
    (folder / "0001.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(ValueError, match=r"0001\.png \(frame 1\): not a readable image"):
        list(open_frames(folder))


# ---- intrinsics of another resolution ----------------------------------------------------------------------


def test_intrinsics_of_another_resolution_are_refused_with_the_scale():
    torch.set_num_threads(1)
    model = load_model(ReconstructorOptions(model="tiny", random_init=True), "test")
    frame = np.zeros((360, 640, 3), np.uint8)
    rec = reconstruct.Reconstructor(model, "spann3r", flow=None, fov=False, intrinsics=[1400, 1400, 960, 540])
    with pytest.raises(ValueError) as err:
        rec.step(frame)
    msg = str(err.value)
    assert msg.startswith("intrinsics=[1400, 1400, 960, 540]: the principal point (960, 540) lies outside the 640x360")
    assert "calibrated at 1920x1080? scale K by 1/3" in msg
    assert rec.state.next_index == 0  # refused: the stream is as it was
    rec = reconstruct.Reconstructor(model, "spann3r", flow=None, fov=False, intrinsics=[30, 30, 319.5, 179.5])
    with pytest.raises(ValueError, match=r"fx=30, fy=30 are implausible for a 640x360 input frame"):
        rec.step(frame)
    # scaled as the message says, the same calibration is accepted
    scaled = [1400 / 3, 1400 / 3, 960.5 / 3 - 0.5, 540.5 / 3 - 0.5]
    rec = reconstruct.Reconstructor(model, "spann3r", flow=None, fov=False, intrinsics=scaled)
    assert rec.step(frame) is None and rec.state.next_index == 1


# ---- max_frames --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value, needle", [(0, "max_frames=0: expected an integer >= 2"), (-1, "max_frames=-1"),
                                           (1, "max_frames=1: a reconstruction needs at least 2 frames")])  # fmt: skip
def test_max_frames_below_two_names_the_option(tmp_path, value, needle):
    video = _video(tmp_path / "clip.avi", _images(4))
    with pytest.raises(ValueError, match=needle):
        reconstruct.main([f"input={video}", f"out={tmp_path / 'out'}", f"max_frames={value}", *ARGS])
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match=needle):
        reconstruct.check_max_frames(value)
    with pytest.raises(ValueError, match=r"max_frames=2\.5: expected an integer"):
        reconstruct.check_max_frames(2.5)


def test_max_frames_with_stride_reads_no_frame_past_the_last_kept_one(tmp_path):
    frames = _folder(tmp_path / "frames", _images(20, seed=13))
    (frames / "10.png").write_bytes(b"garbage")  # the next kept frame: never needed, so never read
    meta = reconstruct.main([f"input={frames}", f"out={tmp_path / 'out'}", "stride=5", "max_frames=2", *ARGS, PNP])
    assert meta["frames"] == 2 and meta["frames_read"] == 6 and meta["frames_declared"] == 20


# ---- input inside out= -------------------------------------------------------------------------------------


def test_an_input_inside_out_is_refused_before_anything_is_removed(tmp_path):
    out = tmp_path / "run"
    _folder(out / "images", _images(3), name="{i:06d}.png")
    (out / "meta.json").write_text("{}")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    (out / "colmap" / "sparse").mkdir(parents=True)
    refused = {
        out / "images": "is images of out=",  # a folder the run writes into
        out: "is out= itself",
        out / "images" / "000001.png": "is images/000001.png of out=",  # a file the run writes
        out / "preview.mp4": "is preview.mp4 of out=",
        out / ".partial-1": "is .partial-1 of out=",  # hidden: a staging folder
        out / ".partial-1" / "x": "lies in .partial-1/ of out=",
        out / "colmap" / "sparse": "is colmap/sparse of out=",
    }
    for given, where in refused.items():
        with pytest.raises(ValueError, match=rf"input={given} {where} {out}.*out= would overwrite the input"):
            reconstruct.main([f"input={given}", f"out={out}", *ARGS])
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    # beside out=, or the user's own entries in it (the swap carries them over), is not where the writer writes
    fine = (tmp_path / "run2" / "images", out / "raw" / "clip.mp4", tmp_path / "clip.mp4", out / "frames")
    for given in (*fine, out / "depth" / "mine", out / "colmap" / "my_video.mp4"):
        reconstruct._check_input_outside_out(str(given), str(out))
    reconstruct._check_input_outside_out("rtsp://tower/live", str(out))


def test_out_at_the_working_folder_is_refused_before_the_model_loads(tmp_path, monkeypatch):
    frames = _folder(tmp_path / "frames", _images(3))
    (tmp_path / "case").mkdir()
    monkeypatch.chdir(tmp_path / "case")
    for given in (".", ".."):
        with pytest.raises(ValueError, match=rf"out={given}: is the working folder"):
            reconstruct.main([f"input={frames}", f"out={given}", *ARGS, PNP])
    assert sorted(os.listdir(tmp_path)) == ["case", "frames"] and os.listdir(tmp_path / "case") == []
