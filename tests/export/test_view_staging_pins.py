"""Pins of the staged output folder (`endo3r.export.staging`) and the 3D viewer's geometry (`endo3r.export.view`)
for behaviour the broader writer and viewer tests leave open: what a rerun carries over and how, what a failed swap
leaves, the resources a run gives back, and the viewer's frustum shape, sizes and validation."""

from __future__ import annotations

import logging
import os
from pathlib import PurePosixPath

import cv2
import numpy as np
import pytest
from _gt_folder import H, W, gt_results
from test_writer_staged_rerun import _siblings, _snapshot

from endo3r.data.schema import DataError
from endo3r.export.ply import read_ply
from endo3r.export.staging import CARRY, StagedFolder
from endo3r.export.view import (
    build_viewer,
    free_port,
    frustum_fov_aspect,
    info_text,
    scene_for_viewer,
    unproject_depth,
)
from endo3r.export.view import main as view_main
from endo3r.export.writer import ResultWriter, classify_entry

# ---- staging ------------------------------------------------------------------------------------------------------


def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def _previous_run(out):
    """A finished-looking `out` with run files and the user's own: a video, and a folder with links in it."""
    (out / "depth").mkdir(parents=True)
    (out / "meta.json").write_text('{"old": true}')
    (out / "depth" / "000000.npy").write_bytes(b"old frame")
    (out / "case.mp4").write_bytes(b"a big video of the user's")
    (out / "clips").mkdir()
    (out / "clips" / "a.mp4").write_bytes(b"clip a")
    (out / "clips" / "latest").symlink_to("a.mp4")  # relative: it must still point at the carried clip
    (out / "clips" / "day1").mkdir()
    (out / "clips" / "today").symlink_to("day1", target_is_directory=True)  # a link to a folder, not a second copy


def _stage_new_run(out) -> StagedFolder:
    staged = StagedFolder(out)
    (staged.path / "depth").mkdir()
    (staged.path / "depth" / "000000.npy").write_bytes(b"new frame")
    (staged.path / "meta.json").write_text('{"new": true}')
    return staged


def test_a_rerun_carries_the_users_files_as_hard_links_and_their_links_as_links(tmp_path):
    """Carrying over copies nothing (a large video in out= is not duplicated on disk) and keeps a link a link."""
    out = tmp_path / "out"
    _previous_run(out)
    inode = os.stat(out / "case.mp4").st_ino
    assert _stage_new_run(out).commit(classify_entry) == 2  # case.mp4 and clips/ (a folder is one entry)
    assert os.stat(out / "case.mp4").st_ino == inode and os.stat(out / "case.mp4").st_nlink == 1  # the same file
    assert (out / "clips" / "latest").is_symlink() and os.readlink(out / "clips" / "latest") == "a.mp4"
    assert (out / "clips" / "latest").read_bytes() == b"clip a"
    assert (out / "clips" / "today").is_symlink() and os.readlink(out / "clips" / "today") == "day1"
    assert (out / "meta.json").read_text() == '{"new": true}' and _siblings(out) == []


def test_a_users_entry_at_a_name_the_new_run_also_wrote_stops_the_swap_and_loses_neither(tmp_path):
    """Where the classifier calls an entry the user's but the new run wrote the same name, nothing is overwritten:
    the commit raises, `out` is as it was and the new run's file is still the new run's."""
    out = tmp_path / "out"
    _previous_run(out)
    before = _snapshot(out)

    def notes_are_the_users(rel: PurePosixPath, kind: str) -> str:
        return CARRY if rel.name == "meta.json" else classify_entry(rel, kind)

    staged = _stage_new_run(out)
    with pytest.raises(OSError, match="cannot carry it over"):
        staged.commit(notes_are_the_users)
    assert _snapshot(out) == before
    assert (staged.path / "meta.json").read_text() == '{"new": true}'
    staged.discard()
    assert _siblings(out) == []


def test_a_failed_second_rename_of_the_swap_puts_the_previous_run_back(tmp_path, monkeypatch):
    """If the new run cannot be renamed into place, the previous run (already set aside) is renamed back."""
    import endo3r.export.staging as staging

    out = tmp_path / "out"
    _previous_run(out)
    before = _snapshot(out)
    staged = _stage_new_run(out)
    real = os.rename

    def rename(src, dst):
        if ".partial-" in str(src) and dst == out:
            raise OSError("simulated: the swap's second rename failed")
        return real(src, dst)

    monkeypatch.setattr(staging.os, "rename", rename)
    with pytest.raises(OSError, match="second rename"):
        staged.commit(classify_entry)
    monkeypatch.setattr(staging.os, "rename", real)
    assert _snapshot(out) == before
    staged.discard()
    assert _siblings(out) == []


def test_the_previous_run_is_set_aside_under_the_staging_folders_tag(tmp_path, monkeypatch, caplog):
    """The swapped-out folder shares the staging folder's `<pid>-<tag>`: that is how a run after a kill between
    the two renames pairs them (and swaps in the finished one)."""
    import endo3r.export.staging as staging

    out = tmp_path / "out"
    _previous_run(out)
    staged = _stage_new_run(out)
    tag = staged.path.name.split(".partial-")[1]
    monkeypatch.setattr(staging.shutil, "rmtree", lambda *a, **k: None)  # the previous run is left where it was put
    with caplog.at_level(logging.WARNING, logger="endo3r.export.staging"):
        staged.commit(classify_entry)
    assert _siblings(out) == [f".out.replaced-{tag}"]


def test_the_new_run_keeps_the_previous_folders_permissions(tmp_path):
    """A rerun replaces the folder, not its mode: a folder the user restricted (0o750) stays restricted."""
    out = tmp_path / "out"
    _previous_run(out)
    os.chmod(out, 0o750)
    _stage_new_run(out).commit(classify_entry)
    assert os.stat(out).st_mode & 0o777 == 0o750


def test_commit_returns_the_number_of_entries_carried_over(tmp_path):
    out = tmp_path / "out"
    _previous_run(out)
    (out / "depth" / "README").write_text("the user's note inside a folder of the run")
    assert _stage_new_run(out).commit(classify_entry) == 3  # case.mp4, clips/, depth/README
    assert (out / "depth" / "README").is_file() and (out / "depth" / "000000.npy").read_bytes() == b"new frame"


def test_a_staging_folder_can_be_committed_once(tmp_path):
    out = tmp_path / "out"
    staged = _stage_new_run(out)
    staged.commit(classify_entry)
    with pytest.raises(ValueError, match="already committed or discarded"):
        staged.commit(classify_entry)
    assert (out / "meta.json").read_text() == '{"new": true}'


def test_after_a_commit_discard_and_keep_unfinished_leave_the_run_alone(tmp_path, caplog):
    """Once swapped in, the run is `out`: neither a later discard nor keep_unfinished touches it or says it did."""
    out = tmp_path / "out"
    staged = _stage_new_run(out)
    staged.commit(classify_entry)
    before = _snapshot(out)
    with caplog.at_level(logging.INFO, logger="endo3r.export.staging"):
        staged.discard()
        assert staged.keep_unfinished() is None
    assert caplog.records == [] and _snapshot(out) == before and _siblings(out) == []


def test_every_way_a_run_ends_gives_its_lock_back(tmp_path):
    """Commit, discard and keep_unfinished close the staging folder's lock; so does a new run's recovery of the
    stale folders it finds: a process that writes many runs does not run out of file descriptors."""
    out = tmp_path / "out"
    before = _open_fds()
    _stage_new_run(out).commit(classify_entry)
    StagedFolder(out).discard()
    kept = StagedFolder(out).keep_unfinished()
    assert kept is not None and kept.name.startswith(".out.unfinished-")
    stale = tmp_path / ".out.partial-999999-deadbeef"
    (stale / "depth").mkdir(parents=True)
    StagedFolder(out).discard()  # its recovery removes `stale`, which it had to lock to know it is not live
    assert not stale.exists() and _open_fds() == before


def test_a_staging_folder_left_empty_by_a_kill_is_removed_not_kept(tmp_path):
    """A run killed before it wrote anything (not even depth/) leaves nothing worth keeping: it is removed."""
    out = tmp_path / "out"
    (tmp_path / ".out.partial-999999-deadbeef").mkdir()
    StagedFolder(out).discard()
    assert _siblings(out) == []


def test_of_two_runs_set_aside_the_newest_is_put_back(tmp_path):
    """After kills between the swap's renames, the most recent previous run (not an older one) becomes `out`."""
    out = tmp_path / "out"
    for tag, mtime in (("111-aaaaaaaa", 1_000_000), ("222-bbbbbbbb", 2_000_000)):
        old = tmp_path / f".out.replaced-{tag}"
        old.mkdir()
        (old / "meta.json").write_text(tag)
        os.utime(old, (mtime, mtime))
    StagedFolder(out).discard()
    assert (out / "meta.json").read_text() == "222-bbbbbbbb" and _siblings(out) == []


def test_a_run_refused_because_another_is_live_removes_its_own_staging_folder_at_once(tmp_path):
    """The refusal cleans up before it raises, not whenever the refused object happens to be collected (the
    exception's traceback keeps it alive as long as the caller holds the error)."""
    out = tmp_path / "out"
    first = StagedFolder(out)
    with pytest.raises(ValueError, match="is writing into it now") as refused:
        StagedFolder(out)
    assert refused.value is not None and _siblings(out) == [first.path.name]
    first.discard()


def test_an_unwritable_folder_above_out_is_named_with_what_to_do(tmp_path, monkeypatch):
    """The staging folder goes beside `out`, so the parent must be writable; the error says so (simulated: the
    tests may run as root, whom permissions do not stop)."""
    from pathlib import Path

    real = Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self.name.startswith(".out.partial-"):
            raise PermissionError(13, "Permission denied", str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    with pytest.raises(PermissionError, match=rf"{tmp_path} must be writable"):
        StagedFolder(tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_a_stale_folder_that_vanishes_while_it_is_examined_is_skipped(tmp_path, monkeypatch):
    """Another run may remove a dead run's folder between the listing and the lock: that is not an error."""
    import shutil

    import endo3r.export.staging as staging

    out = tmp_path / "out"
    stale = tmp_path / ".out.partial-999999-deadbeef"
    stale.mkdir()
    real = staging._try_lock

    def raced(path):
        if path == stale:
            shutil.rmtree(stale)  # the other run got there first
        return real(path)

    monkeypatch.setattr(staging, "_try_lock", raced)
    StagedFolder(out).discard()
    assert _siblings(out) == []


# ---- viewer -------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clip():
    return gt_results()


def _write(results, out, fps: float = 4.0, conf_thresh: float = 1.5) -> None:
    """Like `_gt_folder.write_folder`, at another frame rate (4 fps: frame i is at i / 4 s) and threshold."""
    writer = ResultWriter(out, conf_thresh=conf_thresh, ply_stride=2, preview=False, fps=fps)
    for r in results:
        writer.add(r)
    writer.close()


@pytest.fixture(scope="module")
def folder(clip, tmp_path_factory):
    out = tmp_path_factory.mktemp("view") / "rec"
    _write(clip, out)
    return out


def test_frustum_shape_of_non_square_pixels_and_refused_focals():
    """fx != fy: the vertical angle comes from fy and H, the aspect is tan(fov_x / 2) / tan(fov_y / 2), not W / H;
    a K that `check_K` refuses gives no frustum."""
    K = np.array([[100.0, 0, 30], [0, 50.0, 20], [0, 0, 1]])
    fov, aspect = frustum_fov_aspect(K, (40, 60))
    assert fov == pytest.approx(2 * np.arctan(40 / 100))  # H / (2 fy) = 0.4
    assert aspect == pytest.approx((60 / 200) / (40 / 100))  # 0.75, where W / H is 1.5
    for row, focal in ((0, 0.0), (1, -50.0)):  # a zero fx, a negative fy
        K_bad = K.copy()
        K_bad[row, row] = focal
        with pytest.raises(ValueError, match="positive focal lengths"):
            frustum_fov_aspect(K_bad, (40, 60))
    scaled = 2.0 * K  # a homogeneous scale: fx, fy read from it would be another camera's
    with pytest.raises(ValueError, match=r"^K: expected a last row \[0, 0, 1\], got \[0\.0, 0\.0, 2\.0\]$"):
        frustum_fov_aspect(scaled, (40, 60))


def test_unprojection_keeps_only_finite_positive_depths_at_their_pixels():
    """Zero and negative depths (a point at or behind the camera centre) are skipped like NaN and inf; the others
    land at d K^-1 (u, v, 1), moved by T_wc."""
    depth = np.array([[2.0, 0.0, -1.0], [np.nan, np.inf, 4.0]], np.float32)
    K = np.array([[2.0, 0, 1], [0, 4.0, 0.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [10.0, 20.0, 30.0]
    xyz, v, u = unproject_depth(depth, K, T)
    assert v.tolist() == [0, 1] and u.tolist() == [0, 2]
    np.testing.assert_allclose(xyz, [[2 * (0 - 1) / 2 + 10, 2 * (0 - 0.5) / 4 + 20, 32], [4 * (2 - 1) / 2 + 10,
                                      4 * (1 - 0.5) / 4 + 20, 34]])  # fmt: skip


def test_a_depth_map_or_image_of_another_size_is_named_not_shown(clip, tmp_path):
    """A frame file that does not match K's image size (a copy from another run, a resized export) is an error
    naming the file, not a cloud at wrong pixels."""
    out = tmp_path / "rec"
    _write(clip, out)
    np.save(out / "depth" / "000001.npy", np.ones((H // 2, W), np.float32))  # half the rows
    cv2.imwrite(str(out / "images" / "000002.png"), np.zeros((H // 2, W // 2, 3), np.uint8))
    scene = scene_for_viewer(out)
    with pytest.raises(DataError, match=r"000001\.npy: expected a depth map of shape \(48, 64\)"):
        scene.frame_cloud(1)
    with pytest.raises(DataError, match=r"000002\.png: expected a readable 64x48 image, got 32x24"):
        scene.thumbnail(2)


def test_thumbnails_are_at_most_thumb_px_on_the_longest_side(folder):
    scene = scene_for_viewer(folder, thumb_px=32)
    assert scene.thumbnail(0).shape == (24, 32, 3)  # 48 x 64 halved
    assert scene_for_viewer(folder, thumb_px=500).thumbnail(0).shape == (H, W, 3)  # never enlarged
    with pytest.raises(ValueError, match="thumb_px"):
        scene_for_viewer(folder, thumb_px=0)


def test_scene_extent_is_the_1_to_99_percentile_diagonal_of_the_cloud_and_the_cameras(clip, folder):
    xyz, _ = read_ply(folder / "points.ply")
    both = np.concatenate([xyz.astype(np.float64), [r.T_wc[:3, 3] for r in clip]])
    lo, hi = np.percentile(both, [1, 99], axis=0)
    assert scene_for_viewer(folder).extent == pytest.approx(np.linalg.norm(hi - lo), rel=1e-5)


def test_one_frame_with_an_empty_cloud_is_sized_by_its_median_depth(clip, tmp_path):
    out = tmp_path / "one"
    _write(clip[:1], out, conf_thresh=10.0)  # every confidence is 3: no point passes, points.ply is empty
    scene = scene_for_viewer(out)
    assert len(scene.fused_xyz) == 0 and len(scene) == 1
    assert scene.extent == pytest.approx(float(np.median(clip[0].depth)))


def test_info_gives_the_frames_time_from_the_recorded_fps(folder):
    scene = scene_for_viewer(folder, stride=4)
    assert scene.fps == 4.0 and "t = 0.500 s" in info_text(scene, 2, 1)  # frame 2 at 4 fps


def test_view_cli_reports_a_bad_option_as_a_usage_error(folder, capsys):
    with pytest.raises(SystemExit) as exc:
        view_main([str(folder), "--stride", "0"])
    assert exc.value.code == 2 and "stride: expected >= 1" in capsys.readouterr().err


def test_viewer_defaults_camera_and_toggles(clip, folder):
    """Default sizes are fixed fractions of the scene extent, the start view is upright behind the first camera,
    the slider spans the frames, and the size slider and the toggles reach every node they name."""
    viser = pytest.importorskip("viser")
    scene = scene_for_viewer(folder, max_points=50, stride=4)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        h = build_viewer(server, scene)
        ext, T0 = scene.extent, clip[0].T_wc
        assert h.fused.point_size == pytest.approx(0.003 * ext) and h.frame_cloud.point_size == h.fused.point_size
        assert h.current.scale == pytest.approx(0.05 * ext) and h.frustums[1].scale == pytest.approx(0.05 * ext)
        up = -T0[:3, 1]  # image rows grow downwards: up is the first camera's -y
        np.testing.assert_allclose(server.initial_camera.up, up, atol=1e-9)
        np.testing.assert_allclose(server.initial_camera.position, T0[:3, 3] - 0.6 * ext * T0[:3, 2] + 0.3 * ext * up)
        np.testing.assert_allclose(server.initial_camera.look_at, np.median(scene.fused_xyz, axis=0), atol=1e-6)
        assert h.gui["frame"].max == len(scene) - 1
        np.testing.assert_array_equal(h.frustums[1].image, scene.thumbnail(1))
        h.gui["frame"].value = 2
        np.testing.assert_array_equal(h.current.image, scene.thumbnail(2))  # the highlight shows its own frame
        h.gui["frustum_size"].value = h.gui["frustum_size"].max
        assert h.current.scale == h.frustums[0].scale == pytest.approx(h.gui["frustum_size"].max)
        h.gui["show_frame"].value = False
        assert not h.frame_cloud.visible and not h.current.visible
        h.gui["show_trajectory"].value = False
        assert not h.trajectory.visible
    finally:
        server.stop()
