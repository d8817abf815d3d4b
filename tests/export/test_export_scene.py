"""COLMAP / nerfstudio export of a reconstruction folder, checked against a synthetic clip's exact geometry."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest
from _gt_folder import H, W, gt_results, noise_frames, write_folder

from endo3r.data._common import quat_to_rotation
from endo3r.export.ply import read_ply
from endo3r.export.scene import export_scene
from endo3r.export.scene import main as export_main


@pytest.fixture(scope="module")
def clip_results():
    return gt_results(fov_circle=False)


@pytest.fixture(scope="module")
def exported(clip_results, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    meta = write_folder(clip_results, out)
    written = export_scene(out, ["colmap", "nerfstudio"])
    return out, meta, written


def test_writer_saves_the_frames_as_the_model_saw_them(clip_results, exported):
    out, meta, _ = exported
    assert meta["images"] and meta["fps"] == 25.0  # trajectory time = index / fps
    for r in clip_results:
        bgr = cv2.imread(str(out / "images" / f"{r.index:06d}.png"), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), r.image)


def test_colmap_model_reproduces_cameras_poses_and_points(clip_results, exported):
    out, _, written = exported
    assert written["colmap"] == out / "colmap" / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(written["colmap"]))
    K = clip_results[0].K
    assert rec.num_cameras() == 1 and rec.num_images() == len(clip_results)
    cam = next(iter(rec.cameras.values()))
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (W, H)
    # COLMAP puts the top-left pixel's centre at (0.5, 0.5), ours at (0, 0)
    np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], atol=1e-9)
    by_name = {img.name: img for img in rec.images.values()}
    assert sorted(by_name) == [f"{r.index:06d}.png" for r in clip_results]
    rng = np.random.default_rng(0)
    for r in clip_results:
        img = by_name[f"{r.index:06d}.png"]
        assert (out / "images" / img.name).is_file() and (out / "colmap" / "images" / img.name).is_file()
        np.testing.assert_allclose(img.cam_from_world().matrix(), np.linalg.inv(r.T_wc)[:3], atol=1e-6)
        # a world point of this frame's pointmap projects, through COLMAP's camera and pose, onto its own pixel
        vs, us = rng.integers(0, H, 20), rng.integers(0, W, 20)
        for v, u in zip(vs, us, strict=True):
            uv = img.project_point(r.pts3d_world[v, u].astype(np.float64))
            np.testing.assert_allclose(uv, [u + 0.5, v + 0.5], atol=2e-3)
    xyz, rgb = read_ply(out / "points.ply")
    assert rec.num_points3D() == len(xyz) > 0
    got = sorted((tuple(p.xyz.astype(np.float32)), tuple(p.color)) for p in rec.points3D.values())
    want = sorted((tuple(p), tuple(c)) for p, c in zip(xyz, rgb, strict=True))
    assert got == want


def test_colmap_text_model_follows_the_documented_format(clip_results, exported, capsys):
    out, _, _ = exported
    export_main([str(out), "--to", "colmap", "--text"])
    assert "colmap: wrote" in capsys.readouterr().out
    lines = [ln for ln in (out / "colmap/sparse/0/images.txt").read_text().splitlines() if not ln.startswith("#")]
    for r, line in zip(clip_results, lines[::2], strict=True):  # every image has a (here empty) POINTS2D line
        f = line.split()
        qw, qx, qy, qz, tx, ty, tz = (float(x) for x in f[1:8])
        T_cw = np.linalg.inv(r.T_wc)
        np.testing.assert_allclose(quat_to_rotation([qx, qy, qz, qw]), T_cw[:3, :3], atol=1e-6)
        np.testing.assert_allclose([tx, ty, tz], T_cw[:3, 3], atol=1e-6)
        assert f[9] == f"{r.index:06d}.png"
    cam = (out / "colmap/sparse/0/cameras.txt").read_text().splitlines()[-1].split()
    assert cam[1:4] == ["PINHOLE", str(W), str(H)]


def test_nerfstudio_transforms_use_opengl_axes_and_pixel_centres(clip_results, exported):
    out, meta, written = exported
    assert written["nerfstudio"] == out / "transforms.json"
    tf = json.loads((out / "transforms.json").read_text())
    K = clip_results[0].K
    assert (tf["w"], tf["h"], tf["camera_model"]) == (W, H, "OPENCV")
    intrinsics = [tf["fl_x"], tf["fl_y"], tf["cx"], tf["cy"]]
    np.testing.assert_allclose(intrinsics, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], atol=1e-12)
    assert (out / tf["ply_file_path"]).is_file()
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    rng = np.random.default_rng(1)
    for r, frame in zip(clip_results, tf["frames"], strict=True):
        assert (out / frame["file_path"]).is_file()
        M = np.asarray(frame["transform_matrix"])
        np.testing.assert_allclose(M, r.T_wc @ flip, atol=1e-6)
        # nerfstudio's ray of pixel (u, v) goes through (u + 0.5, v + 0.5): direction (x, -y, -1) in OpenGL axes,
        # scaled by the z-depth, lands on the frame's own world point
        for v, u in zip(rng.integers(0, H, 20), rng.integers(0, W, 20), strict=True):
            d = np.array([(u + 0.5 - tf["cx"]) / tf["fl_x"], -(v + 0.5 - tf["cy"]) / tf["fl_y"], -1.0])
            np.testing.assert_allclose(M[:3, 3] + M[:3, :3] @ d * r.depth[v, u], r.pts3d_world[v, u], atol=1e-3)
        png = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16
        exact = np.load(out / "depth" / f"{r.index:06d}.npy")
        np.testing.assert_allclose(
            png * tf["depth_unit_scale_factor"], exact, atol=0.5 / meta["depth_png_scale"] + 1e-6
        )


def test_cli_on_a_folder_without_images_says_to_rerun(clip_results, tmp_path, capsys):
    write_folder(clip_results, tmp_path, images=False)
    with pytest.raises(SystemExit) as err:
        export_main([str(tmp_path), "--to", "colmap,nerfstudio"])
    assert err.value.code == 2
    msg = capsys.readouterr().err
    assert "images" in msg and "rerun" in msg
    assert not (tmp_path / "colmap").exists() and not (tmp_path / "transforms.json").exists()
    with pytest.raises(ValueError, match="colmap, nerfstudio"):
        export_scene(tmp_path, ["colmapp"])


def test_reconstruct_with_export_writes_frames_and_model(tmp_path, capsys):
    from endo3r.reconstruct import main as reconstruct_main

    frames = noise_frames(tmp_path / "frames", 3, seed=3)
    out = tmp_path / "out"
    args = [f"input={frames}", f"out={out}", "random_init=true", "model=tiny", "policy=spann3r", "flow=null"]
    # pycolmap: its adaptive RANSAC finds cameras even for random weights, and only those frames are exported
    args += ["preview=false", "pnp={backend: pycolmap, max_points: 200}"]
    with pytest.raises(ValueError, match="export"):  # a misspelt format fails before the model runs
        reconstruct_main([*args, "export=[colmapp]"])
    assert not out.exists()
    meta = reconstruct_main([*args, "export=[colmap]"])
    assert meta["exported"] == {"colmap": str(out / "colmap" / "sparse" / "0")}
    assert "exported colmap" in capsys.readouterr().out
    rec = pycolmap.Reconstruction(str(out / "colmap" / "sparse" / "0"))
    assert meta["frames"] == 3 and 0 < rec.num_images() == 3 - len(meta["pose_failed_frames"])
    assert all((out / "images" / img.name).is_file() for img in rec.images.values())
    assert not (out / "transforms.json").exists()
