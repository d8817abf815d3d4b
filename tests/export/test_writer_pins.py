"""Pins of `endo3r.export.writer` for behaviour the broader writer tests leave open: which leftovers of a previous
run a rerun removes and which look-alikes it keeps, the writer's defaults and boundaries (confidence threshold,
PNG range, max voxels), the voxel grid's validation and view counts, the preview's colours and codec probe, and what
`close()` and `save_results` write or refuse."""

from __future__ import annotations

import dataclasses
import json
import warnings

import cv2
import numpy as np
import pytest
from _gt_folder import gt_results, write_folder
from test_export_voxel import _frame, _strip_frames
from test_view_staging_pins import _open_fds
from test_writer_staged_rerun import _failing, _siblings

import endo3r.export.writer as writer_mod
from endo3r.data.schema import DataError
from endo3r.export.ply import read_ply
from endo3r.export.writer import UNITS_MM, ResultWriter, VoxelFusion, codec_works, output_names, save_results


@pytest.fixture(scope="module")
def clip():
    return gt_results()


def _rgb(n: int) -> np.ndarray:
    return np.zeros((n, 3), np.uint8)


# ---- what a rerun removes and keeps ----------------------------------------------------------------------------------


def test_a_rerun_removes_the_previous_runs_half_written_files_and_partial_exports(clip, tmp_path):
    """A run killed mid-write leaves temporary names (meta.json.tmp, depth/*.npy.tmp, the unfinished preview, a
    COLMAP model being renamed into place), and the command writes trajectory.png: all are the old run's, and a
    frame index past 999999 (seven digits) is still a frame file: none of them may survive into the new run."""
    out = tmp_path / "out"
    write_folder(clip, out)
    stale = ["meta.json.tmp", ".preview-partial.mp4", "trajectory.png", "depth/000003.npy.tmp", "depth/1000000.png"]
    for name in stale:
        (out / name).write_bytes(b"the killed run's")
    (out / "colmap" / "sparse" / "0.partial").mkdir(parents=True)
    (out / "colmap" / "sparse" / "0.partial" / "cameras.bin").write_bytes(b"half a model")
    write_folder(clip[:2], out)
    left = [name for name in [*stale, "colmap"] if (out / name).exists()]
    assert left == []
    assert sorted(p.name for p in (out / "depth").iterdir()) == [
        f"{i:06d}.{e}" for i in range(2) for e in ("npy", "png")
    ]


def test_a_rerun_keeps_the_users_entries_that_only_look_like_run_files(clip, tmp_path):
    """Only files at the writer's exact names are the run's: a folder of the user's at such a name (even at a frame
    file's name inside depth/) and a file whose name merely starts like a frame's are carried over, not deleted."""
    out = tmp_path / "out"
    write_folder(clip, out)
    (out / "meta.json.tmp").mkdir()  # a folder, never written by the writer
    (out / "meta.json.tmp" / "mine.txt").write_text("kept")
    (out / "depth" / "000009.npy").mkdir()
    (out / "depth" / "000009.npy" / "mine.txt").write_text("kept")
    (out / "depth" / "000000.png.bak").write_bytes(b"the user's backup")
    write_folder(clip[:2], out)
    assert (out / "meta.json.tmp" / "mine.txt").read_text() == "kept"
    assert (out / "depth" / "000009.npy" / "mine.txt").read_text() == "kept"
    assert (out / "depth" / "000000.png.bak").read_bytes() == b"the user's backup"


def test_a_dangling_link_at_the_depth_folders_name_is_refused_before_writing(tmp_path):
    """A link to nothing where the run puts depth/ is not a folder either: carried over, it would collide."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "depth").symlink_to(tmp_path / "gone", target_is_directory=True)
    with pytest.raises(ValueError, match=r"out/depth: is a file"):
        ResultWriter(out, preview=False)
    assert _siblings(out) == [] and (out / "depth").is_symlink()


def test_output_names_list_the_fov_mask_a_scope_clip_writes(tmp_path):
    """The command's summary of what it wrote names fov_mask.png when the field of view is not the whole frame."""
    meta = write_folder(gt_results(fov_circle=True), tmp_path / "out")
    on_disk = {p.name + ("/" if p.is_dir() else "") for p in (tmp_path / "out").iterdir()}
    assert "fov_mask.png" in on_disk and set(output_names(meta)) == on_disk


def test_a_field_of_view_covering_the_whole_frame_writes_no_mask(clip, tmp_path):
    """A mask that is everywhere inside says nothing: no fov_mask.png (the exports would hand it on), no meta key."""
    full = [dataclasses.replace(r, fov=np.ones(r.depth.shape, bool)) for r in clip]
    meta = write_folder(full, tmp_path / "out")
    assert meta["fov_inside_fraction"] == 1.0 and "fov_mask" not in meta
    assert not (tmp_path / "out" / "fov_mask.png").exists()


# ---- defaults and boundaries of the per-frame files ------------------------------------------------------------------


def test_default_cloud_keeps_confidence_above_1_5_at_every_second_pixel(tmp_path):
    """ResultWriter and save_results default to conf_thresh 1.5 (strictly above: 1.5 itself is left out) and
    ply_stride 2, as FrameResult.conf documents."""
    h, w = 4, 6
    v, u = np.mgrid[:h, :w]
    pts = np.stack([u, v, np.full((h, w), 10.0)], -1).astype(np.float64)
    conf = np.full((h, w), 3.0)
    conf[0, 0], conf[0, 2] = 1.5, 1.2  # at strided pixels: the threshold itself, and a value between 1 and 1.5
    frame = _frame(0, pts, conf, np.zeros((h, w, 3), np.uint8))
    want = pts[::2, ::2][conf[::2, ::2] > 1.5]
    assert len(want) == 4  # 6 strided pixels, 2 of them not confident enough
    writer = ResultWriter(tmp_path / "a", preview=False)
    writer.add(frame)
    writer.close()
    save_results([frame], tmp_path / "b")
    for out in ("a", "b"):
        xyz, _ = read_ply(tmp_path / out / "points.ply")
        np.testing.assert_array_equal(xyz, want.astype(np.float32))


def test_the_deepest_depth_of_the_png_range_is_written_as_65535(clip, tmp_path):
    """Frame 0 of constant depth 1 fixes the range at 4 (png_headroom 4): depth 4 maps to exactly 65535, the largest
    value, and is a depth; only beyond it is a pixel "too deep" (0, counted)."""
    one = np.ones(clip[0].depth.shape, np.float32)
    deep = one.copy()
    deep[0, 0], deep[0, 1] = 4.0, np.nextafter(np.float32(4.0), np.float32(5.0))
    writer = ResultWriter(tmp_path, preview=False)
    writer.add(dataclasses.replace(clip[0], depth=one))
    writer.add(dataclasses.replace(clip[1], depth=deep))
    meta = writer.close()
    assert meta["depth_png_scale"] == 65535.0 / 4.0 and meta["depth_png_overflow_px"] == 1
    png = cv2.imread(str(tmp_path / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert png[0, :3].tolist() == [65535, 0, 16384]  # 1 * 16383.75 rounds to 16384


def test_a_huge_finite_depth_is_too_deep_for_the_png_without_a_numpy_overflow(clip, tmp_path):
    """depth * scale is taken in float64: a float32 depth near its maximum is counted too deep and written 0, and no
    RuntimeWarning of an overflow to inf reaches the user's log (or a warnings-as-errors caller)."""
    huge = clip[1].depth.copy()
    huge[3, 3] = np.finfo(np.float32).max
    writer = ResultWriter(tmp_path, preview=False)
    writer.add(clip[0])
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        writer.add(dataclasses.replace(clip[1], depth=huge))
    assert writer.close()["depth_png_overflow_px"] == 1
    assert cv2.imread(str(tmp_path / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)[3, 3] == 0


def test_trajectory_lines_hold_index_over_fps_and_the_pose_to_nine_digits(clip, tmp_path):
    """trajectory.txt (TUM: t tx ty tz qx qy qz qw) is read by evo and others by timestamp: t = index / fps to 6
    decimals; the pose's values keep 9 significant digits."""
    writer = ResultWriter(tmp_path, preview=False, fps=3.0)
    for r in clip:
        writer.add(r)
    writer.close()
    rows = np.loadtxt(tmp_path / "trajectory.txt")
    np.testing.assert_allclose(rows[:, 0], [r.index / 3.0 for r in clip], rtol=0, atol=5e-7)
    np.testing.assert_allclose(rows[:, 1:4], [r.T_wc[:3, 3] for r in clip], rtol=1e-8, atol=1e-12)


def test_the_fov_mask_is_the_last_frames_even_when_its_camera_fit_failed(tmp_path):
    """The field of view comes from the image, not the pose: a failed camera fit does not keep an older mask."""
    results = gt_results(fov_circle=True)
    wider = results[-1].fov.copy()
    wider[:, : wider.shape[1] // 2] = True
    results[-1] = dataclasses.replace(results[-1], fov=wider, pose_ok=False)
    write_folder(results, tmp_path)
    mask = cv2.imread(str(tmp_path / "fov_mask.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(mask > 0, wider)


def test_the_npy_depth_is_float32_whatever_the_results_dtype(clip, tmp_path):
    """depth/*.npy is documented float32 (exact values of the model's output): a float64 depth is stored as such."""
    r = dataclasses.replace(clip[0], depth=clip[0].depth.astype(np.float64))
    write_folder([r], tmp_path)
    npy = np.load(tmp_path / "depth" / "000000.npy")
    assert npy.dtype == np.float32
    np.testing.assert_array_equal(npy, clip[0].depth)


# ---- the voxel grid --------------------------------------------------------------------------------------------------


def test_voxel_fusion_refuses_a_grid_of_no_voxels_or_a_view_count_below_one():
    with pytest.raises(ValueError, match="max_voxels must be >= 1"):
        VoxelFusion(1.0, max_voxels=0)
    with pytest.raises(ValueError, match="min_views=0: expected >= 1"):
        VoxelFusion(1.0, min_views=0)


def test_voxel_fusion_skips_points_of_zero_weight_or_with_any_non_finite_coordinate():
    """A zero-weight point alone in its voxel would be a 0/0 (NaN) mean; a NaN in one coordinate has no voxel."""
    fusion = VoxelFusion(1.0)
    xyz = np.array([[0.5, 0.5, 0.5], [5.5, 5.5, 5.5], [np.nan, 9.5, 9.5], [3.5, np.inf, 3.5]])
    fusion.add(xyz, _rgb(4), np.array([1.0, 0.0, 1.0, 1.0]), frame=0)
    out, _, dropped = fusion.result()
    np.testing.assert_array_equal(out, [[0.5, 0.5, 0.5]])
    assert dropped == 0 and fusion.occupied == 1


def test_a_grid_of_exactly_max_voxels_is_not_coarsened():
    """max_voxels is the most held: reaching it is fine, only exceeding it doubles the voxel size."""
    fusion = VoxelFusion(1.0, max_voxels=4, min_merge=1)
    four = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [4.5, 0.5, 0.5], [6.5, 0.5, 0.5]])
    fusion.add(four, _rgb(4), np.ones(4), frame=0)
    assert fusion.voxel == 1.0 and fusion.coarsened == [] and len(fusion.result()[0]) == 4
    fusion.add(np.array([[8.5, 0.5, 0.5]]), _rgb(1), np.ones(1), frame=1)
    assert fusion.voxel == 2.0 and len(fusion.coarsened) == 1  # the first two share a voxel of 2: 4 again


def test_coarsening_counts_a_frame_seen_in_two_merged_voxels_as_one_view():
    """Two voxels of the same single frame merged by a doubling are still seen by one frame: min_views=2 drops the
    merged voxel, and keeps the one a second frame saw again."""
    fusion = VoxelFusion(1.0, max_voxels=2, min_views=2, min_merge=1)
    fusion.add(np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [4.5, 0.5, 0.5]]), _rgb(3), np.ones(3), frame=0)
    assert fusion.voxel == 2.0  # 3 voxels > 2: [0, 2) holds the first two, [4, 6) the third
    fusion.add(np.array([[4.5, 0.5, 0.5]]), _rgb(1), np.ones(1), frame=1)
    out, _, dropped = fusion.result()
    np.testing.assert_array_equal(out, [[4.5, 0.5, 0.5]])
    assert dropped == 1


def test_the_coarsening_record_names_the_index_of_the_frame_that_caused_it(tmp_path):
    """meta.json ply_voxel_coarsened says at which frame the grid was coarsened: the stream's frame index."""
    frames = [dataclasses.replace(r, index=100 + r.index) for r in _strip_frames(6, h=30, w=40)]
    writer = ResultWriter(tmp_path, preview=False, images=False, ply_stride=1, voxel=0.25, max_points=2000)
    first = None
    for r in frames:
        writer.add(r)
        if first is None and writer.fusion.coarsened:
            first = r.index
    meta = writer.close()
    assert first is not None and meta["ply_voxel_coarsened"][0]["frame"] == first


# ---- preview ---------------------------------------------------------------------------------------------------------


def test_preview_colours_near_red_and_far_blue_over_frame0s_1st_to_99th_percentile(tmp_path):
    """The preview's depth half is turbo over frame 0's 1st-99th percentile depth range (recorded in meta.json): a
    depth near the range's start is red, one near its end blue, no depth (NaN) is drawn as far; the input half shows
    the RGB input in its own colours."""
    h, w = 32, 48
    ramp = np.linspace(10.0, 110.0, h * w, dtype=np.float32).reshape(h, w)  # every depth once: 1% is not the min
    lo, hi = np.percentile(ramp, [1, 99])
    split = np.full((h, w), lo + 0.15 * (hi - lo), np.float32)  # columns: near | far | no depth
    split[:, w // 4 :] = lo + 0.85 * (hi - lo)
    split[:, w // 2 :] = np.nan
    red = np.zeros((h, w, 3), np.uint8)
    red[..., 0] = 220
    frames = [_frame(i, np.zeros((h, w, 3)), np.full((h, w), 3.0), red) for i in range(2)]
    frames = [dataclasses.replace(f, depth=d) for f, d in zip(frames, (ramp, split), strict=True)]
    writer = ResultWriter(tmp_path, preview=True, images=False, fps=5.0)
    for r in frames:
        writer.add(r)
    meta = writer.close()
    np.testing.assert_allclose(meta["preview_depth_range"], [lo, hi], rtol=1e-6)
    video = cv2.VideoCapture(str(tmp_path / "preview.mp4"))
    video.read()
    ok, bgr = video.read()
    video.release()
    assert ok
    row = bgr[h // 2].astype(int)  # BGR: red is the last channel
    near, far, none = row[w + w // 8], row[w + 3 * w // 8], row[w + 3 * w // 4]
    assert near[2] > near[0] + 100 and far[0] > far[2] + 100, (near, far)
    assert none[2] < 90, none  # turbo's far end is dark blue; its near end (R ~ 120) would mean "close"
    assert row[w // 2][2] > 150 and row[w // 2][0] < 60  # the red input stays red


def test_a_constant_first_frame_and_a_slow_frame_rate_still_give_a_playable_preview(clip, tmp_path):
    """A first frame of one depth has no spread: its range is widened (no 0/0 in the colour map), and a frame rate
    below 1 is written at 1 frame per second."""
    flat = np.full(clip[0].depth.shape, 5.0, np.float32)
    writer = ResultWriter(tmp_path, preview=True, images=False, fps=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for r in clip:
            writer.add(dataclasses.replace(r, depth=flat))
    meta = writer.close()
    lo, hi = meta["preview_depth_range"]
    assert lo == 5.0 and 5.0 < hi <= 5.0 + 1e-5
    video = cv2.VideoCapture(str(tmp_path / "preview.mp4"))
    assert video.get(cv2.CAP_PROP_FPS) == 1.0 and int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == len(clip)
    video.release()


class _FakeVideo:
    """A cv2.VideoWriter stand-in: `opens` or not, creating its file as some builds do; writes `payload` bytes per
    frame, at `write` or (`buffered`) only at `release`."""

    opens, payload, buffered = False, b"", False

    def __init__(self, path, *args):
        self.path, self.frames = path, 0
        open(path, "wb").close()

    def isOpened(self):  # noqa: N802 (OpenCV's name)
        return self.opens

    def write(self, frame):
        self.frames += 1
        if not self.buffered:
            with open(self.path, "ab") as f:
                f.write(self.payload)

    def release(self):
        if self.buffered:
            with open(self.path, "ab") as f:
                f.write(self.payload * self.frames)


def test_an_encoder_that_refuses_the_preview_size_leaves_no_partial_video(clip, tmp_path, monkeypatch):
    monkeypatch.setattr(writer_mod, "codec_works", lambda fourcc: True)
    monkeypatch.setattr(cv2, "VideoWriter", _FakeVideo)  # every codec "works" at the probe's size, none at this one
    writer = ResultWriter(tmp_path, preview=True, fps=25.0)
    writer.add(clip[0])
    monkeypatch.undo()
    meta = writer.close()
    assert meta["preview"] is None and meta["preview_codec"] is None
    assert not (tmp_path / ".preview-partial.mp4").exists() and not (tmp_path / "preview.mp4").exists()


def test_the_codec_probe_accepts_only_an_encoder_that_opens_and_leaves_a_non_empty_file(monkeypatch):
    """Some builds open a writer and then write nothing, others leave a file without opening: neither is a codec.
    An encoder that buffers its frames until `release` is one (the probe releases before it looks)."""
    cases = {
        "opens, writes nothing": ({"opens": True}, False),
        "does not open, leaves a file": ({"payload": b"frame"}, False),
        "opens and writes": ({"opens": True, "payload": b"frame"}, True),
        "opens, writes at release": ({"opens": True, "payload": b"frame", "buffered": True}, True),
    }
    for case, (attrs, works) in cases.items():
        monkeypatch.setattr(cv2, "VideoWriter", type("Fake", (_FakeVideo,), attrs))
        assert codec_works.__wrapped__("mp4v") is works, case  # uncached: the cache holds the real build's answers


# ---- close() and save_results ----------------------------------------------------------------------------------------


def test_a_frame_cut_short_inside_a_file_write_leaves_no_temporary_file(clip, tmp_path, monkeypatch):
    """An interruption between writing a frame file's temporary name and its rename leaves the .tmp behind; an
    interrupted close() removes it with the rest of that frame."""
    writer = ResultWriter(tmp_path, preview=False, fps=25.0)
    writer.add(clip[0])
    real = writer_mod._replace_bytes

    def cut_before_the_rename(path, data, fsync=False):
        if path.parent.name == "images":
            path.with_name(path.name + ".tmp").write_bytes(data[: len(data) // 2])
            raise KeyboardInterrupt
        real(path, data, fsync)

    monkeypatch.setattr(writer_mod, "_replace_bytes", cut_before_the_rename)
    with pytest.raises(KeyboardInterrupt):
        writer.add(clip[1])
    monkeypatch.undo()
    assert writer.close(interrupted=True)["frames"] == 1
    assert [p.name for p in tmp_path.rglob("*.tmp")] == []
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == ["000000.png"]


def test_closing_a_writer_with_no_frame_is_refused_and_creates_nothing(tmp_path):
    out = tmp_path / "out"
    writer = ResultWriter(out, preview=False)
    with pytest.raises(ValueError, match=r"out: no frame was written"):
        writer.close()
    assert not out.exists() and _siblings(out) == []


def test_close_extra_entries_reach_meta_json_but_may_not_replace_the_writers_own(clip, tmp_path):
    out = tmp_path / "out"
    writer = ResultWriter(out, preview=False, fps=25.0)
    writer.add(clip[0])
    assert writer.close(extra={"source_frames": 7})["source_frames"] == 7
    assert json.loads((out / "meta.json").read_text())["source_frames"] == 7
    writer = ResultWriter(out, preview=False, fps=25.0)
    writer.add(clip[0])
    writer.add(clip[1])
    with pytest.raises(ValueError, match=r"\['frames'\] are the writer's own"):
        writer.close(extra={"frames": 99})
    meta = json.loads((out / "meta.json").read_text())  # the refused run is given up: out is the previous run
    assert meta["frames"] == 1 and meta["source_frames"] == 7 and _siblings(out) == []


def test_abort_closes_the_trajectory_file_and_the_preview(clip, tmp_path):
    """A process that gives many runs up (a live session restarted) must not leak a file per run."""
    before = _open_fds()
    writer = ResultWriter(tmp_path / "out", preview=True, fps=25.0)
    writer.add(clip[0])
    writer.abort()
    assert _open_fds() == before and not (tmp_path / "out").exists()


def test_save_results_passes_metric_and_voxel_on(clip, tmp_path):
    meta = save_results(clip, tmp_path, fps=25.0, metric=True, voxel=0.5)
    assert meta["units"] == UNITS_MM and meta["ply_voxel"] == 0.5
    assert json.loads((tmp_path / "meta.json").read_text())["ply_voxel_requested"] == 0.5


def test_save_results_gives_the_run_up_at_once_when_the_results_fail(clip, tmp_path):
    """The staging folder goes as the error leaves save_results, not when the writer is collected: the caller's
    traceback (held here) keeps the writer alive."""
    out = tmp_path / "out"
    with pytest.raises(DataError, match="frame 1") as err:
        save_results(_failing(clip, at=1), out, fps=25.0)
    assert err.value.__traceback__ is not None and _siblings(out) == [] and not out.exists()


@pytest.mark.parametrize("no_depth", [np.nan, 0.0, -1.0])
def test_a_first_frame_without_depth_does_not_fix_the_png_or_preview_range(tmp_path, no_depth):
    # a black frame before the scope sees tissue has no depth (not finite, or not positive): the next frame's depths
    # set both ranges instead of a made-up one that would write every later PNG as 0 and draw every later preview
    # frame all far (a first frame of zeros once fixed the preview range at [0, 1e-6])
    clip = gt_results()
    w = ResultWriter(tmp_path / "rec", preview=True)
    w.add(dataclasses.replace(clip[0], depth=np.full_like(clip[0].depth, no_depth)))
    for r in clip[1:]:
        w.add(r)
    meta = w.close()
    usable = clip[1].depth[np.isfinite(clip[1].depth) & (clip[1].depth > 0)]
    assert meta["depth_png_scale"] == pytest.approx(65535 / (np.percentile(usable, 99.9) * 4.0))
    assert meta["preview_depth_range"] == pytest.approx(list(np.percentile(usable, [1, 99])))
    first = cv2.imread(str(tmp_path / "rec" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    second = cv2.imread(str(tmp_path / "rec" / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert not first.any() and second.all()
    np.testing.assert_allclose(second / meta["depth_png_scale"], clip[1].depth, atol=1 / meta["depth_png_scale"])


def test_an_empty_point_cloud_is_warned_about_naming_conf_thresh(tmp_path, caplog):
    clip = gt_results()
    with caplog.at_level("WARNING", logger="endo3r.export.writer"):
        meta = save_results(clip, tmp_path / "rec", conf_thresh=1e9)
    assert meta["ply_points"] == 0
    (line,) = [r.getMessage() for r in caplog.records if "points.ply is empty" in r.getMessage()]
    assert "conf_thresh=1e+09" in line
    caplog.clear()
    with caplog.at_level("WARNING", logger="endo3r.export.writer"):
        save_results(clip, tmp_path / "rec2")
    assert not [r for r in caplog.records if "points.ply is empty" in r.getMessage()]
