"""Frames the writer must not pass on as good: failed camera fits, depths the PNG cannot hold, non-finite points;
and the unit every output is in."""

from __future__ import annotations

import dataclasses
import json
import logging

import cv2
import numpy as np
import pycolmap
import pytest
import torch

from endo3r.export.checkpoint import METRIC_KEY, export_weights, metric_from_hparams
from endo3r.export.colmap import write_colmap
from endo3r.export.ply import read_ply, write_ply
from endo3r.export.scene import export_scene, load_reconstruction_folder
from endo3r.export.scene import main as export_main
from endo3r.export.writer import UNITS_MM, UNITS_MODEL
from endo3r.model.checkpoint import read_checkpoint
from tests.export._gt_folder import gt_results, write_folder


@pytest.fixture(scope="module")
def clip():
    return gt_results()


def _failed(r, T_wc):
    """`r` as the online loop returns a frame whose PnP failed: T_wc carried over, pose_ok False."""
    return dataclasses.replace(r, T_wc=T_wc.copy(), pose_ok=False)


def _confident_points(r, stride=2, thresh=1.5):
    pts = r.pts3d_world[::stride, ::stride]
    return pts[(r.conf[::stride, ::stride] > thresh) & np.isfinite(pts).all(-1)]


def _sorted_rows(a):
    return a[np.lexsort(a.T[::-1])]


def test_failed_camera_fit_is_recorded_and_left_out_of_exports_and_cloud(clip, tmp_path):
    results = [clip[0], _failed(clip[1], clip[0].T_wc), clip[2]]
    meta = write_folder(results, tmp_path)
    assert meta["pose_failed_frames"] == [1]
    assert json.loads((tmp_path / "meta.json").read_text())["pose_failed_frames"] == [1]
    assert len((tmp_path / "trajectory.txt").read_text().splitlines()) == 3  # one line per frame, as before
    # the cloud holds exactly the confident points of frames 0 and 2
    want = np.concatenate([_confident_points(clip[0]), _confident_points(clip[2])])
    xyz, _ = read_ply(tmp_path / "points.ply")
    assert meta["ply_points"] == len(want) == len(xyz)
    np.testing.assert_array_equal(_sorted_rows(xyz), _sorted_rows(want.astype(np.float32)))

    folder = load_reconstruction_folder(tmp_path)
    assert folder.pose_failed.tolist() == [False, True, False]
    export_scene(tmp_path, ["colmap", "nerfstudio"])
    frames = json.loads((tmp_path / "transforms.json").read_text())["frames"]
    assert [f["file_path"] for f in frames] == ["images/000000.png", "images/000002.png"]
    assert [f["depth_file_path"] for f in frames] == ["depth/000000.png", "depth/000002.png"]
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "0"))
    by_name = {im.name: im for im in rec.images.values()}
    assert sorted(by_name) == ["000000.png", "000002.png"]
    T_cw = np.vstack([by_name["000002.png"].cam_from_world().matrix(), [0, 0, 0, 1]])
    np.testing.assert_allclose(np.linalg.inv(T_cw), clip[2].T_wc, atol=1e-9)


def test_keep_failed_poses_exports_every_frame_and_cli_flag(clip, tmp_path, capsys):
    write_folder([clip[0], _failed(clip[1], clip[0].T_wc), clip[2]], tmp_path)
    export_scene(tmp_path, ["nerfstudio", "colmap"], keep_failed_poses=True)
    assert len(json.loads((tmp_path / "transforms.json").read_text())["frames"]) == 3
    assert pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "0")).num_images() == 3
    export_main([str(tmp_path), "--to", "nerfstudio"])
    assert len(json.loads((tmp_path / "transforms.json").read_text())["frames"]) == 2
    export_main([str(tmp_path), "--to", "nerfstudio", "--keep-failed-poses"])
    frames = json.loads((tmp_path / "transforms.json").read_text())["frames"]
    assert len(frames) == 3
    # the kept frame carries frame 0's camera, as trajectory.txt does
    np.testing.assert_allclose(np.array(frames[1]["transform_matrix"]), np.array(frames[0]["transform_matrix"]))


def test_all_frames_failed_is_a_clear_error_unless_kept(clip, tmp_path, caplog):
    I = np.eye(4)
    with caplog.at_level(logging.WARNING, logger="endo3r.export.writer"):
        meta = write_folder([_failed(r, I) for r in clip], tmp_path)
    assert meta["pose_failed_frames"] == [0, 1, 2] and meta["ply_points"] == 0
    messages = [r.getMessage() for r in caplog.records]
    assert sum(m.startswith("frame ") and "camera fit failed" in m for m in messages) == 1  # once, not per frame
    assert any("camera fit failed for 3 of 3 frames" in m for m in messages)
    with pytest.raises(ValueError, match=r"failed for all 3 frames.*--keep-failed-poses"):
        export_scene(tmp_path, ["nerfstudio"])
    assert export_scene(tmp_path, ["nerfstudio"], keep_failed_poses=True)["nerfstudio"].is_file()


def test_old_folder_without_the_key_loads_and_exports_every_frame(clip, tmp_path):
    write_folder([clip[0], _failed(clip[1], clip[0].T_wc), clip[2]], tmp_path)
    meta = json.loads((tmp_path / "meta.json").read_text())
    for key in ("pose_failed_frames", "units", "depth_png_overflow_px", "depth_png_nonpositive_px"):
        del meta[key]
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    assert not load_reconstruction_folder(tmp_path).pose_failed.any()
    export_scene(tmp_path, ["nerfstudio"])
    assert len(json.loads((tmp_path / "transforms.json").read_text())["frames"]) == 3


@pytest.mark.parametrize(
    ("value", "match"),
    [("1", "list of frame indices"), ([1.5], "list of frame indices"), ([True], "list of frame indices"),
     ([7], r"frame\(s\) \[7\] that trajectory.txt does not have")],
)  # fmt: skip
def test_malformed_pose_failed_frames_is_named(clip, tmp_path, value, match):
    write_folder(clip[:2], tmp_path)
    meta = json.loads((tmp_path / "meta.json").read_text())
    (tmp_path / "meta.json").write_text(json.dumps({**meta, "pose_failed_frames": value}))
    with pytest.raises(ValueError, match=r"meta\.json: .*" + match):
        load_reconstruction_folder(tmp_path)


def test_depth_png_is_zero_where_depth_is_invalid_or_too_deep(clip, tmp_path, caplog):
    d0 = clip[0].depth
    f1, f2 = clip[1].depth.copy(), clip[2].depth.copy()
    with caplog.at_level(logging.WARNING, logger="endo3r.export.writer"):
        # the scale is known only after frame 0; write frame 0, then build the bad frames from it
        from endo3r.export.writer import ResultWriter

        writer = ResultWriter(tmp_path, ply_stride=2, preview=True, fps=25.0)
        writer.add(clip[0])
        top = 65535.0 / writer.scale  # deepest depth the PNG holds
        f1[0, :5] = [np.inf, -np.inf, -3.0, 0.0, np.nan]
        f1[1, :3] = [top * 1.5, top * 1.001, (65535.0 - 0.4) / writer.scale]  # 2 too deep, 1 just inside
        f2[2, :4] = top * 10.0
        writer.add(dataclasses.replace(clip[1], depth=f1))
        writer.add(dataclasses.replace(clip[2], depth=f2))
        meta = writer.close()
    assert meta["depth_png_overflow_px"] == 1 + 2 + 4  # +inf, two in frame 1's row 1, four in frame 2
    assert meta["depth_png_nonpositive_px"] == 3  # -inf, -3, 0
    assert sum("deeper than the depth PNGs' range" in r.getMessage() for r in caplog.records) == 1
    png1 = cv2.imread(str(tmp_path / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    png2 = cv2.imread(str(tmp_path / "depth" / "000002.png"), cv2.IMREAD_UNCHANGED)
    assert png1[0, :5].tolist() == [0] * 5 and png1[1, :2].tolist() == [0, 0] and png1[1, 2] == 65535
    assert png2[2, :4].tolist() == [0] * 4
    # everywhere else the PNG decodes to the depth within half a step
    ok = np.isfinite(f1) & (f1 > 0) & (f1 * writer.scale <= 65535)
    np.testing.assert_allclose(png1[ok] / meta["depth_png_scale"], f1[ok], atol=0.5 / writer.scale + 1e-6)
    assert (png1[~ok] == 0).all()
    # the npy keeps the float values
    npy = np.load(tmp_path / "depth" / "000001.npy")
    np.testing.assert_array_equal(npy, f1)
    assert np.isfinite(d0).all()  # frame 0 (the fixture) is untouched


def test_frame0_scale_ignores_non_positive_depths(clip, tmp_path):
    d = clip[0].depth.copy()
    base = write_folder([clip[0]], tmp_path / "a")["depth_png_scale"]
    d[:, : d.shape[1] // 2] = -1e6  # would drag the 99.9th percentile if counted
    d[0, 0] = np.inf
    meta = write_folder([dataclasses.replace(clip[0], depth=d)], tmp_path / "b")
    valid = clip[0].depth[:, clip[0].depth.shape[1] // 2 :]
    assert meta["depth_png_scale"] == pytest.approx(65535.0 / (4.0 * np.percentile(valid, 99.9)))
    assert base > 0


@pytest.mark.parametrize("voxel", [None, 0.5])
def test_non_finite_points_never_reach_the_cloud_or_colmap(clip, tmp_path, voxel):
    bad = clip[0].pts3d_world.copy()
    bad[0, 0] = np.nan
    bad[2, 2, 1] = np.inf
    bad[4, 4, 2] = -np.inf
    results = [dataclasses.replace(clip[0], pts3d_world=bad), clip[1]]
    meta = write_folder(results, tmp_path, voxel=voxel)
    xyz, _ = read_ply(tmp_path / "points.ply")
    assert len(xyz) == meta["ply_points"] > 0 and np.isfinite(xyz).all()
    if voxel is None:  # every confident finite point, and no other
        assert len(xyz) == len(_confident_points(results[0])) + len(_confident_points(clip[1]))
    export_scene(tmp_path, ["colmap"])
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "0"))
    assert rec.num_points3D() == len(xyz)
    assert all(np.isfinite(p.xyz).all() for p in rec.points3D.values())


def test_colmap_refuses_non_finite_points_and_export_drops_them_from_old_clouds(clip, tmp_path):
    write_folder(clip[:2], tmp_path)
    xyz, rgb = read_ply(tmp_path / "points.ply")
    with pytest.raises(ValueError, match=r"write_colmap: 1 of \d+ points have non-finite coordinates \(e.g. row 3"):
        bad = xyz.copy()
        bad[3, 1] = np.nan
        write_colmap(tmp_path / "x", clip[0].K, clip[0].depth.shape, np.eye(4)[None], ["a.png"], bad, rgb)
    old = xyz.copy()
    old[5] = np.inf
    write_ply(tmp_path / "points.ply", old, rgb)  # a cloud an older writer could leave
    export_scene(tmp_path, ["colmap"])
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "0"))
    assert rec.num_points3D() == len(xyz) - 1


def test_meta_units_say_mm_only_for_a_metric_model(clip, tmp_path):
    assert write_folder(clip[:1], tmp_path / "a")["units"] == UNITS_MODEL
    assert write_folder(clip[:1], tmp_path / "b", metric=True)["units"] == UNITS_MM == "mm"
    assert "arbitrary" in UNITS_MODEL


def _hparams(metric_scale, weights=None):
    loss = {"options": {"metric_scale": metric_scale}}
    if weights is not None:
        loss["weights"] = weights
    return {"model_cfg": {}, "loss_cfg": loss, "optim_cfg": {}}


def test_metric_from_training_config():
    assert metric_from_hparams(_hparams(True)) is True  # L_conf's default weight is 1
    assert metric_from_hparams(_hparams(True, {"conf": 0.0})) is False  # no L_conf: nothing supervised the scale
    assert metric_from_hparams(_hparams(True, {"conf": None})) is False
    assert metric_from_hparams(_hparams(False, {"conf": 1.0})) is False
    assert metric_from_hparams({"model_cfg": {}}) is None
    assert metric_from_hparams(None) is None


def test_exported_checkpoint_records_metric_and_reads_it_back(tmp_path):
    from endo3r.model.config import load_model_config
    from endo3r.model.endo3r import Endo3R

    cfg = load_model_config("tiny")
    torch.manual_seed(0)
    state = {"net." + k: v for k, v in Endo3R(cfg).state_dict().items()}
    for metric_scale, want in ((True, True), (False, None)):
        ckpt = tmp_path / f"last_{metric_scale}.ckpt"
        torch.save({"state_dict": state, "hyper_parameters": {**_hparams(metric_scale), "model_cfg": cfg.to_dict()}},
                   ckpt)  # fmt: skip
        assert read_checkpoint(ckpt).metric is bool(metric_scale)
        out = export_weights(ckpt, tmp_path / f"mine_{metric_scale}.pth")
        data = torch.load(out, map_location="cpu", weights_only=True)
        assert data.get(METRIC_KEY) is want
        assert read_checkpoint(out).metric is want
    released = tmp_path / "released.pth"
    torch.save({"model": {k.removeprefix("net."): v for k, v in state.items()}}, released)
    assert read_checkpoint(released).metric is None


def test_reconstruct_writes_mm_units_only_for_a_checkpoint_that_records_metric(tmp_path):
    from endo3r.model.config import load_model_config
    from endo3r.model.endo3r import Endo3R
    from endo3r.reconstruct import main as reconstruct_main
    from tests.export._gt_folder import noise_frames

    cfg = load_model_config("tiny")
    torch.manual_seed(0)
    state = {"net." + k: v for k, v in Endo3R(cfg).state_dict().items()}
    frames = noise_frames(tmp_path / "frames", 2, seed=4)
    units = {}
    for metric_scale in (True, False):
        ckpt = tmp_path / f"last_{metric_scale}.ckpt"
        torch.save({"state_dict": state, "hyper_parameters": {**_hparams(metric_scale), "model_cfg": cfg.to_dict()}},
                   ckpt)  # fmt: skip
        out = tmp_path / f"out_{metric_scale}"
        reconstruct_main([f"input={frames}", f"out={out}", f"ckpt={export_weights(ckpt, ckpt.with_suffix('.pth'))}",
                          "policy=spann3r", "flow=null", "preview=false"])  # fmt: skip
        units[metric_scale] = json.loads((out / "meta.json").read_text())["units"]
    assert units == {True: UNITS_MM, False: UNITS_MODEL}
