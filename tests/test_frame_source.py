"""`endo3r.frames.open_frames`: one open (a video) or one listing (a folder) gives a reconstruct run its frames,
their declared count and fps; the single-purpose helpers built on it keep their answers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import endo3r.frames as frames
import endo3r.reconstruct as reconstruct

H, W = 64, 80
ARGS = ["random_init=true", "model=tiny", "policy=spann3r", "flow=null", "preview=false", "images=false"]
PNP = "pnp={backend: opencv, max_points: 200, ransac_iters: 20}"


def _images(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    return [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(n)]


def _video(path, n: int, fps: float):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    for img in _images(n):
        vw.write(img)
    vw.release()
    return path


def _folder(path, n: int):
    path.mkdir()
    for i, img in enumerate(_images(n)):
        cv2.imwrite(str(path / f"{i}.png"), img)
    return path


@pytest.fixture
def opens(monkeypatch):
    """The arguments of every `cv2.VideoCapture` made while the test runs (the real class does the work)."""
    made: list = []
    real = cv2.VideoCapture

    def counting(*args):
        made.append(args)
        return real(*args)

    monkeypatch.setattr(frames.cv2, "VideoCapture", counting)
    return made


def test_a_reconstruct_run_opens_its_video_once_for_frames_count_and_fps(tmp_path, opens, monkeypatch):
    torch.set_num_threads(1)
    video = _video(tmp_path / "clip.avi", 3, 20.0)
    totals: list = []
    real_bar = reconstruct.progress_bar

    def progress_bar(it, **kw):  # the progress bar's total is the container's declared count
        totals.append(kw.get("total"))
        return real_bar(it, **kw)

    monkeypatch.setattr(reconstruct, "progress_bar", progress_bar)
    out = tmp_path / "out"
    meta = reconstruct.main([f"input={video}", f"out={out}", *ARGS, PNP])
    assert meta["frames"] == 3
    assert [a for a in opens if a == (str(video),)] == [(str(video),)]  # one open gave all three
    assert totals == [3]
    times = np.loadtxt(out / "trajectory.txt")[:, 0]
    np.testing.assert_allclose(times, np.arange(3) / 20.0, atol=1e-6)  # the fps of that same open


def test_a_reconstruct_run_lists_its_folder_once(tmp_path, opens, monkeypatch):
    torch.set_num_threads(1)
    folder = _folder(tmp_path / "frames", 3)
    listed: list = []
    real = frames._image_files
    monkeypatch.setattr(frames, "_image_files", lambda p: listed.append(p) or real(p))
    out = tmp_path / "out"
    meta = reconstruct.main([f"input={folder}", f"out={out}", *ARGS, PNP])
    assert meta["frames"] == 3 and listed == [folder] and opens == []
    times = np.loadtxt(out / "trajectory.txt")[:, 0]
    np.testing.assert_allclose(times, np.arange(3) / 1.0, atol=1e-6)  # a folder declares no fps: 1


def test_one_open_answers_count_fps_and_frames(tmp_path, opens):
    video = _video(tmp_path / "clip.avi", 4, 12.5)
    with frames.open_frames(video) as src:
        assert (src.kind, src.count, src.fps) == ("video", 4, 12.5)
        got = list(src)
        assert src.fps == 12.5  # read before the frames ran out: still known after
    assert len(opens) == 1 and len(got) == 4 and all(f.shape == (H, W, 3) and f.dtype == np.uint8 for f in got)
    ref = cv2.VideoCapture(str(video))
    ok, bgr = ref.read()
    ref.release()
    np.testing.assert_array_equal(got[0], cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    with pytest.raises(ValueError, match="its frames were read already; open it again"):
        list(src)
    late = frames.open_frames(video)
    list(late)  # read to the end: the capture is released, and a never-asked rate is not guessed
    with pytest.raises(ValueError, match=r"clip.avi: its frame rate was asked after the capture was released"):
        _ = late.fps


def test_a_folder_is_listed_once_and_needs_no_capture(tmp_path, opens, monkeypatch):
    folder = _folder(tmp_path / "frames", 3)
    (folder / "10.png").write_bytes(cv2.imencode(".png", np.full((H, W, 3), 7, np.uint8))[1].tobytes())
    listed: list = []
    real = frames._image_files
    monkeypatch.setattr(frames, "_image_files", lambda p: listed.append(p) or real(p))
    src = frames.open_frames(folder)
    assert (src.kind, src.count, src.fps) == ("folder", 4, None)
    got = list(src)
    assert len(got) == 4 and got[-1][0, 0].tolist() == [7, 7, 7]  # 10.png after 2.png
    assert listed == [folder] and opens == []
    assert frames.source_fps(folder) is None and listed == [folder]  # the rate of a folder needs no listing


def test_devices_and_streams_open_once_and_declare_no_count(opens, monkeypatch):
    class Capture:
        def __init__(self, arg):
            opens.append((arg,))

        def isOpened(self):
            return True

        def get(self, prop):
            return {cv2.CAP_PROP_FPS: 30.0, cv2.CAP_PROP_FRAME_COUNT: -1.0}[prop]

        def read(self):
            return False, None

        def release(self):
            pass

    monkeypatch.setattr(frames.cv2, "VideoCapture", Capture)
    for source, arg, name in (("0", 0, "capture device 0"), ("rtsp://tower/live", "rtsp://tower/live", None)):
        opens.clear()
        src = frames.open_frames(source)
        assert (src.count, src.fps, src.name) == (None, 30.0, name or source) and opens == [(arg,)]
        assert list(src) == [] and opens == [(arg,)]
        assert frames.frame_count(source) is None and opens == [(arg,)]  # a live source is not opened for a count


def test_unreadable_inputs_fail_at_the_first_frame_as_before(tmp_path):
    missing = frames.open_frames(tmp_path / "missing.mp4")
    assert (missing.kind, missing.count, missing.fps) == ("missing", None, None)
    with pytest.raises(FileNotFoundError, match=r"missing.mp4 does not exist \(expected a video file, a folder"):
        next(iter(missing))
    fake = tmp_path / "clip.mp4"
    fake.write_bytes(b"\x00" * 64)
    broken = frames.open_frames(fake)
    assert broken.count is None and broken.fps is None
    with pytest.raises(ValueError, match=f"{fake}: OpenCV cannot open it as a video"):
        next(iter(broken))
    empty = tmp_path / "empty"
    empty.mkdir()
    assert frames.open_frames(empty).count == 0
    with pytest.raises(ValueError, match=f"{empty}: no images"):
        next(iter(frames.open_frames(empty)))


def test_a_capture_device_that_is_not_there_says_so_before_any_frame():
    # "OpenCV cannot open it as a video" reads wrong for a camera index: say what to check
    with frames.open_frames("9") as src:
        err = src.open_error()
    assert isinstance(err, ValueError) and str(err).startswith("capture device 9: cannot be opened (no camera at")


def test_an_absent_camera_prints_no_opencv_warnings_and_leaves_its_log_level(capfd):
    # each capture backend OpenCV tries warns on its own (V4L2, FFMPEG, ...); the one line of open_error says it all
    level = cv2.utils.logging.getLogLevel()
    with frames.open_frames("9") as src:
        assert not src._capture.isOpened()
    assert "WARN" not in capfd.readouterr().err
    assert cv2.utils.logging.getLogLevel() == level


def test_files_open_error_found_complete_are_not_checked_again_when_read(tmp_path, monkeypatch):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.jpg"), np.full((8, 8, 3), 100, np.uint8))
    calls = []
    real = frames.truncation
    monkeypatch.setattr(frames, "truncation", lambda p, data=None: calls.append(p) or real(p, data))
    src = frames.open_frames(tmp_path)
    assert src.open_error() is None and len(calls) == 3
    assert len(list(src)) == 3 and len(calls) == 3  # the tails were read once, up front
    assert len(list(frames.open_frames(tmp_path))) == 3 and len(calls) == 6  # without open_error: at each frame
