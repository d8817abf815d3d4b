"""preview.mp4's codec: H.264 (avc1 / H264) where this OpenCV writes it, else mp4v, else no preview; meta.json
records which, and the printed list of a folder's files is what the writer wrote."""

from __future__ import annotations

import json

import cv2
import numpy as np

import endo3r.export.writer as writer
from endo3r.export.writer import PREVIEW_CODECS, ResultWriter, codec_works, output_names
from endo3r.reconstruct import FrameResult

H, W, FRAMES = 32, 48, 3


def _frames() -> list[FrameResult]:
    rng = np.random.default_rng(0)
    K = np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    out = []
    for i in range(FRAMES):
        depth = (50.0 + 10.0 * rng.random((H, W))).astype(np.float32)
        pts = np.dstack([rng.random((H, W)), rng.random((H, W)), depth]).astype(np.float32)
        image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        out.append(FrameResult(i, pts, np.full((H, W), 3.0, np.float32), depth, K, np.eye(4), image))
    return out


def _write(out) -> dict:
    w = ResultWriter(out, fps=5.0)
    for r in _frames():
        w.add(r)
    return w.close()


def test_the_probe_tells_a_working_codec_from_an_unknown_one():
    assert codec_works("mp4v")  # every OpenCV build with a video backend writes MPEG-4 part 2
    assert not codec_works("zzzz")  # no such fourcc


def test_falls_back_to_mp4v_without_an_h264_encoder(tmp_path, monkeypatch):
    tried = []

    def probe(fourcc: str) -> bool:
        tried.append(fourcc)
        return fourcc == "mp4v"

    monkeypatch.setattr(writer, "codec_works", probe)
    meta = _write(tmp_path)
    assert tried == list(PREVIEW_CODECS)  # H.264 first, in order
    assert meta["preview_codec"] == "mp4v" and meta["preview"]
    assert json.loads((tmp_path / "meta.json").read_text())["preview_codec"] == "mp4v"
    video = cv2.VideoCapture(str(tmp_path / "preview.mp4"))
    assert video.isOpened() and int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == FRAMES
    fourcc = int(video.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    ok, frame = video.read()
    video.release()
    assert fourcc.lower() in ("mp4v", "fmp4")  # FFmpeg's decoder names MPEG-4 part 2 FMP4
    assert ok and frame.shape == (H, 2 * W, 3)  # input | depth side by side
    assert not (tmp_path / ".preview-partial.mp4").exists()


def test_no_codec_means_no_preview_and_a_complete_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(writer, "codec_works", lambda fourcc: False)
    meta = _write(tmp_path)
    assert meta["preview"] is None and meta["preview_codec"] is None
    assert not (tmp_path / "preview.mp4").exists() and not (tmp_path / ".preview-partial.mp4").exists()
    assert "preview.mp4" not in output_names(meta)


def test_the_real_probe_records_the_codec_the_file_has(tmp_path):
    meta = _write(tmp_path)
    assert meta["preview_codec"] in PREVIEW_CODECS
    # the first codec this OpenCV writes, by the same probe
    assert meta["preview_codec"] == next(c for c in PREVIEW_CODECS if codec_works(c))


def test_output_names_are_exactly_the_written_top_level_entries(tmp_path):
    meta = _write(tmp_path)
    names = output_names(meta)
    assert "meta.json" in names and "preview.mp4" in names and "images/" in names
    on_disk = {p.name + ("/" if p.is_dir() else "") for p in tmp_path.iterdir()}
    assert set(names) == on_disk
