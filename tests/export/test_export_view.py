"""The 3D viewer's geometry, checked against a synthetic clip's exact pointmaps and poses; a viser smoke test."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from _gt_folder import H, W, gt_results, pointmap, write_folder

from endo3r.data._common import quat_to_rotation
from endo3r.export.ply import read_ply
from endo3r.export.view import free_port, scene_for_viewer, subsample_uniform
from endo3r.export.view import main as view_main


@pytest.fixture(scope="module")
def clip_results():
    return gt_results(fov_circle=True)


@pytest.fixture(scope="module")
def folder(clip_results, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    write_folder(clip_results, out)
    return out


@pytest.mark.parametrize("stride", [1, 3])
def test_frame_clouds_are_the_gt_pointmaps_at_the_strided_finite_pixels(clip_results, folder, stride):
    scene = scene_for_viewer(folder, stride=stride)
    assert len(scene) == len(clip_results) and scene.fps == 25.0
    for k, r in enumerate(clip_results):
        xyz, rgb = scene.frame_cloud(k)
        gt = pointmap(r.depth.astype(np.float64), r.K, r.T_wc)[::stride, ::stride]
        ok = np.isfinite(r.depth[::stride, ::stride])
        assert 0 < ok.sum() < ok.size  # the image circle leaves NaN corners that must be skipped
        assert xyz.shape == (ok.sum(), 3) and xyz.dtype == np.float32
        np.testing.assert_allclose(xyz, gt[ok], atol=1e-4)
        np.testing.assert_array_equal(rgb, r.image[::stride, ::stride][ok])


def test_frustums_carry_T_wc_in_opencv_axes(clip_results, folder):
    scene = scene_for_viewer(folder, stride=2)
    K = clip_results[0].K
    # viser's frustum spans x = +-tan(fov / 2) * aspect, y = +-tan(fov / 2) at z = 1: the image's half-extents
    assert np.tan(scene.fov / 2) == pytest.approx(H / (2 * K[1, 1]), rel=1e-12)
    assert np.tan(scene.fov / 2) * scene.aspect == pytest.approx(W / (2 * K[0, 0]), rel=1e-12)
    for k, (cam, r) in enumerate(zip(scene.cameras, clip_results, strict=True)):
        assert cam.index == r.index
        np.testing.assert_allclose(cam.position, r.T_wc[:3, 3], atol=1e-6)
        w, x, y, z = cam.wxyz
        np.testing.assert_allclose(quat_to_rotation([x, y, z, w]), r.T_wc[:3, :3], atol=1e-6)
        # in the frustum's local frame (R_pl = wxyz, t_pl = position) the frame's points lie ahead (+z), to the
        # right (+x) of the principal point for columns right of cx, and below it (+y) for rows below cy
        xyz, _ = scene.frame_cloud(k)
        local = (xyz - cam.position) @ quat_to_rotation([x, y, z, w])
        _, v, u = _pixels(r.depth, scene.stride)
        assert (local[:, 2] > 0).all()
        np.testing.assert_allclose(local[:, 0] / local[:, 2], (u - K[0, 2]) / K[0, 0], atol=1e-5)
        np.testing.assert_allclose(local[:, 1] / local[:, 2], (v - K[1, 2]) / K[1, 1], atol=1e-5)


def _pixels(depth, stride):
    v, u = np.mgrid[: depth.shape[0] : stride, : depth.shape[1] : stride]
    ok = np.isfinite(depth[::stride, ::stride])
    return ok, v[ok], u[ok]


def test_fused_cloud_is_a_uniform_subset_within_max_points(folder):
    xyz_all, rgb_all = read_ply(folder / "points.ply")
    full = scene_for_viewer(folder, max_points=10**9)
    assert full.fused_total == len(xyz_all) and len(full.fused_xyz) == len(xyz_all)
    np.testing.assert_array_equal(full.fused_xyz, xyz_all)
    small = scene_for_viewer(folder, max_points=25, seed=3)
    assert small.fused_total == len(xyz_all) > 25 and len(small.fused_xyz) == 25
    rows = {(tuple(p), tuple(c)) for p, c in zip(xyz_all, rgb_all, strict=True)}
    picked = [(tuple(p), tuple(c)) for p, c in zip(small.fused_xyz, small.fused_rgb, strict=True)]
    assert len(set(picked)) == 25 and set(picked) <= rows
    idx = subsample_uniform(1000, 100, seed=0)
    assert len(idx) == 100 and (np.diff(idx) > 0).all() and 0 <= idx[0] and idx[-1] < 1000
    # uniform: each tenth of the range holds about a tenth of the sample (binomial sd 3 of 10 over 20 seeds)
    counts = sum(np.bincount(subsample_uniform(1000, 100, seed=s) // 100, minlength=10) for s in range(20))
    assert counts.min() > 150 and counts.max() < 250
    with pytest.raises(ValueError, match="max_points"):
        scene_for_viewer(folder, max_points=0)
    with pytest.raises(ValueError, match="stride"):
        scene_for_viewer(folder, stride=0)


def test_folder_without_images_fails_with_the_loaders_message(clip_results, tmp_path, capsys):
    out = tmp_path / "noimg"
    write_folder(clip_results, out, images=False)
    with pytest.raises(FileNotFoundError, match=r"missing the input frames .*images=true"):
        scene_for_viewer(out)
    with pytest.raises(SystemExit) as exc:
        view_main([str(out)])
    assert exc.value.code == 2 and "missing the input frames" in capsys.readouterr().err


def test_missing_depth_map_is_named(clip_results, tmp_path):
    out = tmp_path / "nodepth"
    write_folder(clip_results, out)
    (out / "depth" / "000001.npy").unlink()
    with pytest.raises(FileNotFoundError, match=r"000001\.npy"):
        scene_for_viewer(out)


def test_missing_viser_names_the_extra(folder, monkeypatch):
    from endo3r.export import view

    monkeypatch.setitem(sys.modules, "viser", None)  # makes `import viser` raise ImportError
    with pytest.raises(ImportError, match=r'pip install -e "\.\[viz\]"'):
        view.serve(folder)


def test_viser_viewer_builds_and_follows_the_slider(folder):
    viser = pytest.importorskip("viser")
    from endo3r.export.view import build_viewer

    scene = scene_for_viewer(folder, max_points=50, stride=2)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        h = build_viewer(server, scene, max_frustums=2)
        assert sorted(h.frustums) == [0, 2]  # every 2nd camera of 3
        np.testing.assert_array_equal(h.fused.points, scene.fused_xyz)
        np.testing.assert_array_equal(h.frame_cloud.points, scene.frame_cloud(0)[0])
        assert h.trajectory.points.shape == (len(scene) - 1, 2, 3)
        np.testing.assert_allclose(h.trajectory.points[:, 1], [c.position for c in scene.cameras[1:]], atol=1e-6)
        for k, f in h.frustums.items():  # the frustum poses viser holds are T_wc
            T = scene.cameras[k].T_wc
            np.testing.assert_allclose(viser.transforms.SO3(np.asarray(f.wxyz)).as_matrix(), T[:3, :3], atol=1e-6)
            np.testing.assert_allclose(f.position, T[:3, 3], atol=1e-6)
        assert not h.frustums[0].visible  # hidden under the highlighted one

        h.gui["frame"].value = 2  # runs the slider's callback
        assert h.selected == 2
        np.testing.assert_allclose(h.current.position, scene.cameras[2].position, atol=1e-6)
        np.testing.assert_allclose(h.current.wxyz, scene.cameras[2].wxyz, atol=1e-6)
        np.testing.assert_array_equal(h.frame_cloud.points, scene.frame_cloud(2)[0])
        np.testing.assert_array_equal(h.frame_cloud.colors, scene.frame_cloud(2)[1])
        assert h.frustums[0].visible and not h.frustums[2].visible
        assert "frame **2**" in h.gui["info"].content
        h.step()  # wraps to the first frame
        assert h.selected == 0

        h.gui["point_size"].value = h.gui["point_size"].max
        assert h.fused.point_size == h.frame_cloud.point_size == pytest.approx(h.gui["point_size"].max)
        h.gui["show_fused"].value = False
        h.gui["show_cameras"].value = False
        assert not h.fused.visible and not any(f.visible for f in h.frustums.values())
        with pytest.raises(ValueError, match="frame slider"):
            h.show_frame(len(scene))
    finally:
        server.stop()


class _RecordingFrustum:
    """A frustum handle that logs every visibility it is given (each is a message to every browser)."""

    def __init__(self, handle, k: int, log: list[int]):
        object.__setattr__(self, "_handle", handle)
        object.__setattr__(self, "_k", k)
        object.__setattr__(self, "_log", log)

    def __getattr__(self, name):
        return getattr(self._handle, name)

    def __setattr__(self, name, value):
        if name == "visible":
            self._log.append(self._k)
        setattr(self._handle, name, value)


def test_a_slider_step_sets_only_the_frustums_whose_visibility_changes(folder):
    viser = pytest.importorskip("viser")
    from endo3r.export.view import build_viewer

    scene = scene_for_viewer(folder, max_points=50, stride=2)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        h = build_viewer(server, scene)
        assert sorted(h.frustums) == [0, 1, 2]
        log: list[int] = []
        h.frustums = {k: _RecordingFrustum(f, k, log) for k, f in h.frustums.items()}

        def visible() -> list[bool]:
            return [bool(h.frustums[k].visible) for k in range(3)]

        h.gui["frame"].value = 1
        assert visible() == [True, False, True] and sorted(log) == [0, 1]  # frame 2's frustum is left alone
        log.clear()
        h.gui["frame"].value = 2
        assert visible() == [True, True, False] and sorted(log) == [1, 2]
        log.clear()
        h.show_frame(2)  # the same frame again: nothing changes
        assert log == []
        h.gui["show_failed"].value = False  # no camera failed here: nothing to hide
        assert visible() == [True, True, False] and log == []
        h.gui["show_cameras"].value = False
        assert visible() == [False, False, False] and sorted(log) == [0, 1]
        log.clear()
        h.gui["frame"].value = 0  # hidden cameras stay hidden as the slider moves
        assert visible() == [False, False, False] and log == []
        h.gui["show_cameras"].value = True
        assert visible() == [False, True, True] and sorted(log) == [1, 2]
    finally:
        server.stop()
