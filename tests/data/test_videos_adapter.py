"""The generic `videos` adapter: ids from nested paths, globs (case, hidden files, overlaps), isolated failures."""

from __future__ import annotations

import dataclasses
import fnmatch
from pathlib import Path

import cv2
import numpy as np
import pytest
from _clips import T, psnr

from endo3r.data import ADAPTERS, open_dataset
from endo3r.data._video import write_video
from endo3r.data.schema import BrokenSequence, DataError
from endo3r.data.videos import VideosDataset, case_insensitive_glob


def _write_avi(path: Path, frames: np.ndarray, fps: float) -> Path:
    """MJPG in AVI: OpenCV's built-in encoder, so this container is always writable."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


@pytest.fixture
def tree(clip, tmp_path) -> Path:
    """Videos in nested folders (two `case1` of the same name), plus files the adapter must not take."""
    root = tmp_path / "my_videos"
    write_video(root / "a" / "case1.mp4", clip.left, clip.fps)
    write_video(root / "b" / "case1.mp4", clip.left[::-1], clip.fps)  # reversed: tells the two apart by content
    _write_avi(root / "b" / "sub" / "Case 2.AVI", clip.left, clip.fps)
    write_video(root / ".trash" / "old.mp4", clip.left, clip.fps)  # hidden folder
    (root / "a" / "._case1.mp4").write_bytes(b"\x00\x05\x16\x07 macOS resource fork")  # hidden file
    (root / "a" / "notes.txt").write_text("not a video\n")
    return root


def test_registered():
    assert ADAPTERS["videos"] is VideosDataset


def test_ids_from_nested_paths_and_frames(clip, tree):
    seqs = open_dataset("videos", tree, {})
    assert [s.id for s in seqs] == ["a_case1", "b_case1", "b_sub_Case_2"]
    assert [s.meta["video"] for s in seqs] == ["a/case1.mp4", "b/case1.mp4", "b/sub/Case 2.AVI"]
    for seq, order in zip(seqs, [1, -1, 1], strict=True):
        assert len(seq) == T and seq.dataset == "videos" and seq.files() == [tree / seq.meta["video"]]
        frames = list(seq.frames())
        assert [f.index for f in frames] == list(range(T))
        for f, want in zip(frames, clip.left[::order], strict=True):
            assert f.image.shape == want.shape and f.image.dtype == np.uint8
            assert f.K is None and f.depth_gt is None and f.T_wc is None
            assert psnr(f.image, want) > 28, (seq.id, f.index)  # lossy codecs; the other clip's frames are far off
        assert frames[1].timestamp == pytest.approx(1 / clip.fps)


def test_stride_and_slack_options(clip, tree):
    (seq, *_) = open_dataset("videos", tree, {"stride": 2, "count_slack": 0})
    assert len(seq) == (T + 1) // 2 and seq.length_slack == 0
    got = [f.image for f in seq.frames()]
    assert len(got) == len(seq) and psnr(got[1], clip.left[2]) > 28
    with pytest.raises(ValueError, match="videos.options.stride: expected >= 1"):
        open_dataset("videos", tree, {"stride": 0})


def test_globs_select_and_case(tree):
    ids = lambda opts: [s.id for s in open_dataset("videos", tree, opts)]  # noqa: E731
    assert ids({"video_globs": ["b/**/*.mp4", "b/*.mp4"]}) == ["b_case1"]  # overlapping globs count a file once
    assert ids({"video_globs": ["**/*.avi"]}) == ["b_sub_Case_2"]  # case-insensitive by default
    assert ids({"video_globs": ["**/*.avi"], "ignore_case": True}) == ids({"video_globs": ["**/*.AVI"]})
    with pytest.raises(DataError, match=r"my_videos: no videos match \['\*\*/\*\.avi'\].*video_globs"):
        open_dataset("videos", tree, {"video_globs": ["**/*.avi"], "ignore_case": False})
    assert ids({"exclude_globs": ["b/*.MP4", "**/sub/*"]}) == ["a_case1"]
    with pytest.raises(ValueError, match="video_globs: expected at least one glob"):
        open_dataset("videos", tree, {"video_globs": []})
    with pytest.raises(ValueError, match=r"unknown option.*'video_glob'.*valid options are.*video_globs"):
        open_dataset("videos", tree, {"video_glob": "*.mp4"})
    with pytest.raises(DataError, match=r"missing videos dataset root folder"):
        open_dataset("videos", tree / "nowhere", {})


@pytest.mark.parametrize(
    "pattern", ["*.mp4", "**/*.Mov", "x[ab].MOV", "[!]a]z", "a[!x]", "[a-c]1", "[-a]", "[a-]", "[q"]
)
def test_case_insensitive_glob_matches_like_lowercased_fnmatch(pattern):
    names = ["a.mp4", "B.MP4", "xA.mov", "Xb.MOV", "xc.mov", "]z", "AZ", "bz", "ax", "aX", "ay", "B1", "d1", "-", "A",
             "[Q", "q"]  # fmt: skip
    rewritten = case_insensitive_glob(pattern)
    for name in names:
        want = fnmatch.fnmatchcase(name.lower(), pattern.lower())
        assert fnmatch.fnmatchcase(name, rewritten) == want, (pattern, rewritten, name)


def test_a_corrupt_video_fails_alone(clip, tree):
    broken = tree / "c" / "broken.mp4"
    broken.parent.mkdir()
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42 this is not a video")
    seqs = open_dataset("videos", tree, {})
    assert [s.id for s in seqs] == ["a_case1", "b_case1", "b_sub_Case_2", "c_broken"]
    bad = seqs[-1]
    assert isinstance(bad, BrokenSequence) and len(bad) == 0
    with pytest.raises(DataError, match=r"c/broken\.mp4: cannot open video"):
        list(bad.frames())
    assert len(list(seqs[0].frames())) == T  # the others still read


def test_colliding_ids_name_both_files(clip, tmp_path):
    write_video(tmp_path / "a" / "b_c.mp4", clip.left, clip.fps)
    write_video(tmp_path / "a_b" / "c.mp4", clip.left, clip.fps)
    with pytest.raises(DataError, match=r"a/b_c\.mp4 and .*a_b/c\.mp4: both give sequence id 'a_b_c'"):
        open_dataset("videos", tmp_path, {})


def test_dataset_yaml_matches_the_adapter():
    from omegaconf import OmegaConf

    from endo3r.data._common import parse_options

    cfg = OmegaConf.load(Path(__file__).resolve().parents[2] / "configs" / "datasets" / "videos.yaml")
    assert cfg.name == "videos" and ADAPTERS[cfg.source.adapter] is VideosDataset
    parse_options(VideosDataset.Options, OmegaConf.to_container(cfg.source.options), "videos")
    assert str(cfg.source.root).endswith("/videos")
    assert list(cfg.stages) == ["rectify", "optical_flow", "video_depth", "pack"]  # monocular: no stereo_depth
    assert cfg.params.video_depth.backend == "depth_anything_v2"  # the default backend, stated where users look


def test_a_container_without_a_frame_count_is_counted_when_its_length_is_needed(clip, tree, monkeypatch):
    import endo3r.data._video as video_mod

    real_info, counted = video_mod.video_info, []

    def no_count(path):  # what OpenCV reports for a stream recorded without an index
        return dataclasses.replace(real_info(path), n_frames=-1)

    def count(path):
        counted.append(Path(path).name)
        return real_count(path)

    real_count = video_mod.count_frames
    monkeypatch.setattr(video_mod, "video_info", no_count)
    monkeypatch.setattr(video_mod, "count_frames", count)
    seqs = open_dataset("videos", tree, {"stride": 2})
    assert counted == [] and all(not isinstance(s, BrokenSequence) for s in seqs)  # listing stays cheap
    seq = seqs[0]
    assert [f.index for f in seq.frames()] == list(range((T + 1) // 2))  # decoded to the end, no count needed
    assert len(seq) == (T + 1) // 2 and counted == ["case1.mp4"]
    assert len(seq) == (T + 1) // 2 and counted == ["case1.mp4"]  # counted once
    assert seq.count_slack == 0  # the count is exact


def test_the_video_count_is_logged_once_per_folder(tree, caplog):
    # gc and status list the same folder once per mix: one line says how many videos it holds
    with caplog.at_level("INFO", logger="endo3r.data.videos"):
        open_dataset("videos", tree, {})
        open_dataset("videos", tree, {})
    assert [r.getMessage() for r in caplog.records].count(f"videos: 3 videos under {tree}") == 1
