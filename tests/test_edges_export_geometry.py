"""Edge cases of the export, geometry, frame-source and config-path modules: bad input gets the exact error naming
the file / key and what was expected; degenerate geometry (single points, collapsed or empty inputs) gets its
analytic answer."""

from __future__ import annotations

import json
import logging
import re

import cv2
import numpy as np
import pycolmap
import pytest
import torch

from endo3r import frames, paths
from endo3r.data.schema import DataError
from endo3r.export import colmap, nerfstudio, scene
from endo3r.export.ply import read_ply, write_ply
from endo3r.geometry.camera import (
    depth_to_pts3d_cam,
    project,
    rescale_K,
    transform_points,
    unproject,
)
from endo3r.geometry.focal import estimate_focal, focal_base

H, W = 6, 8
K_NP = np.array([[9.0, 0.0, 3.5], [0.0, 11.0, 2.5], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------- geometry/camera


def test_camera_functions_name_the_expected_shape():
    with pytest.raises(ValueError, match=re.escape("K must have shape (..., 3, 3), got (3, 4)")):
        rescale_K(torch.zeros(3, 4), (8, 6), (4, 3))
    with pytest.raises(ValueError, match=re.escape("pts_cam must have shape (..., 3), got (5, 2)")):
        project(torch.ones(5, 2), torch.eye(3))
    with pytest.raises(ValueError, match=re.escape("uv must have shape (..., 2), got (5, 3)")):
        unproject(torch.ones(5, 3), torch.ones(5), torch.eye(3))
    with pytest.raises(ValueError, match=re.escape("depth must have shape (B, H, W), got (6, 8)")):
        depth_to_pts3d_cam(torch.ones(6, 8), torch.eye(3))
    with pytest.raises(ValueError, match=re.escape("T must have shape (..., 4, 4), got (3, 4)")):
        transform_points(torch.zeros(3, 4), torch.ones(2, 3))
    with pytest.raises(ValueError, match=re.escape("image sizes must be positive, got src_size=(8, 0)")):
        rescale_K(torch.eye(3), (8, 0), (4, 3))


def test_a_point_on_the_camera_plane_projects_finite_through_the_eps_floor():
    K = torch.tensor(K_NP)
    uv = project(torch.tensor([[2.0, -1.0, 0.0]], dtype=torch.float64), K, eps=1e-6)
    # x / eps, y / eps through K
    torch.testing.assert_close(uv, torch.tensor([[9.0 * 2e6 + 3.5, 11.0 * -1e6 + 2.5]], dtype=torch.float64))


# ---------------------------------------------------------------- geometry/focal


def _pointmap(f: float, cx: float, cy: float, B: int = 1) -> torch.Tensor:
    K = torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]], dtype=torch.float64)
    depth = 20.0 + torch.arange(B * H * W, dtype=torch.float64).reshape(B, H, W)
    return depth_to_pts3d_cam(depth, K)


def test_focal_with_a_per_image_principal_point_is_exact():
    pts = torch.cat([_pointmap(30.0, 1.0, 4.0), _pointmap(50.0, 6.0, 1.5)])
    f = estimate_focal(pts, pp=torch.tensor([[1.0, 4.0], [6.0, 1.5]], dtype=torch.float64))
    torch.testing.assert_close(f, torch.tensor([30.0, 50.0], dtype=torch.float64))
    # one (cx, cy) pair broadcasts over the batch
    torch.testing.assert_close(estimate_focal(pts[:1], pp=(1.0, 4.0)), torch.tensor([30.0], dtype=torch.float64))


def test_focal_rejects_a_misshapen_principal_point_or_conf():
    pts = _pointmap(30.0, 4.0, 3.0, B=2)
    with pytest.raises(ValueError, match=re.escape("pp must be (cx, cy) or (B, 2), got shape (3, 2)")):
        estimate_focal(pts, pp=torch.zeros(3, 2))
    with pytest.raises(ValueError, match=re.escape("conf must have shape (2, 6, 8), got (2, 8, 6)")):
        estimate_focal(pts, conf=torch.ones(2, 8, 6))


def test_a_single_valid_off_axis_point_gives_its_exact_focal():
    pts = torch.full((1, H, W, 3), float("nan"), dtype=torch.float64)
    # pixel (u=7, v=1) with pp (4, 3) and f = 40: ray (x/z, y/z) = ((7 - 4) / 40, (1 - 3) / 40)
    z = 12.0
    pts[0, 1, 7] = torch.tensor([3.0 / 40.0 * z, -2.0 / 40.0 * z, z], dtype=torch.float64)
    torch.testing.assert_close(estimate_focal(pts), torch.tensor([40.0], dtype=torch.float64))


def test_a_collapsed_pointmap_on_the_optical_axis_gives_nan_not_zero(caplog):
    pts = torch.zeros(2, H, W, 3, dtype=torch.float64)
    pts[..., 2] = 25.0  # every point at (0, 0, 25): every ray is the axis, so no focal is measured
    pts[1] = _pointmap(30.0, 4.0, 3.0)[0]
    with caplog.at_level(logging.WARNING, logger="endo3r.geometry.focal"):
        f = estimate_focal(pts)
    assert torch.isnan(f[0]) and torch.isclose(f[1], torch.tensor(30.0, dtype=torch.float64))
    assert "1 of 2 pointmaps have no valid off-axis pixel" in caplog.text


def test_focal_clip_is_in_units_of_the_60_degree_focal():
    pts = _pointmap(30.0, 4.0, 3.0)
    base = focal_base(H, W)
    assert base == pytest.approx(8 / (2 * np.tan(np.radians(30))))
    torch.testing.assert_close(estimate_focal(pts, max_focal=2.0), torch.tensor([2.0 * base], dtype=torch.float64))


# ---------------------------------------------------------------- export/ply


def test_ply_refuses_bad_arrays_and_round_trips_uncoloured_and_empty_clouds(tmp_path):
    with pytest.raises(ValueError, match=re.escape("write_ply: xyz must be (N, 3), got (4, 2)")):
        write_ply(tmp_path / "a.ply", np.zeros((4, 2)))
    with pytest.raises(ValueError, match=re.escape("write_ply: rgb must be uint8 (4, 3), got float64 (4, 3)")):
        write_ply(tmp_path / "a.ply", np.zeros((4, 3)), np.zeros((4, 3)))
    xyz = np.array([[1.5, -2.0, 3.25], [0.0, 0.0, 7.0]])
    got, rgb = read_ply(write_ply(tmp_path / "plain.ply", xyz))
    assert rgb is None and got.dtype == np.float32
    np.testing.assert_array_equal(got, xyz.astype(np.float32))
    got, rgb = read_ply(write_ply(tmp_path / "empty.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8)))
    assert got.shape == (0, 3) and rgb.shape == (0, 3)


def test_read_ply_names_the_file_and_what_is_wrong(tmp_path):
    good = write_ply(tmp_path / "good.ply", np.ones((3, 3)), np.full((3, 3), 7, np.uint8)).read_bytes()
    cases = {
        "ascii.ply": (good.replace(b"binary_little_endian", b"ascii"), "only binary little-endian PLY is supported"),
        "notply.ply": (b"hello world\n", "not a PLY file (expected a 'ply' ... 'end_header' header)"),
        "short.ply": (good[:-5], "truncated: the header declares 3 vertices (45 bytes), 40 bytes follow it"),
        "double.ply": (good.replace(b"float x", b"double x"), "unsupported PLY properties ['double x']"),
        "noxyz.ply": (good.replace(b"float z", b"float w"), "expected vertex properties x, y, z"),
        "noverts.ply": (good.replace(b"element vertex 3", b"element face 3"), "no 'element vertex <count>' line"),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=re.escape(f"{tmp_path / name}: {message}")):
            read_ply(tmp_path / name)


# ---------------------------------------------------------------- export/nerfstudio


def test_transforms_dict_values_and_refusals():
    T = np.eye(4)[None].repeat(2, 0)
    T[1, :3, 3] = [1.0, 2.0, 3.0]
    out = nerfstudio.transforms_dict(K_NP, (H, W), T, ["a.png", "b.png"])
    assert "depth_unit_scale_factor" not in out and "ply_file_path" not in out
    assert all("depth_file_path" not in fr for fr in out["frames"])
    assert (out["cx"], out["cy"], out["fl_x"], out["fl_y"], out["w"], out["h"]) == (4.0, 3.0, 9.0, 11.0, W, H)
    np.testing.assert_array_equal(
        out["frames"][1]["transform_matrix"], [[1, 0, 0, 1], [0, -1, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]]
    )
    out = nerfstudio.transforms_dict(K_NP, (H, W), T, ["a", "b"], ["da", "db"], depth_png_scale=4.0, ply_path="p.ply")
    assert out["depth_unit_scale_factor"] == 0.25 and out["ply_file_path"] == "p.ply"
    assert [fr["depth_file_path"] for fr in out["frames"]] == ["da", "db"]
    with pytest.raises(ValueError, match=re.escape("transforms_dict: K must be (3, 3), got (2, 3)")):
        nerfstudio.transforms_dict(K_NP[:2], (H, W), T, ["a", "b"])
    with pytest.raises(ValueError, match=re.escape("T_wc must be (N, 4, 4) with N = 3 images, got (2, 4, 4)")):
        nerfstudio.transforms_dict(K_NP, (H, W), T, ["a", "b", "c"])
    with pytest.raises(ValueError, match="transforms_dict: 1 depth paths for 2 images"):
        nerfstudio.transforms_dict(K_NP, (H, W), T, ["a", "b"], ["da"], depth_png_scale=4.0)
    for scale in (None, 0.0, float("nan")):
        with pytest.raises(ValueError, match=f"depth_paths need a positive depth_png_scale, got {scale}"):
            nerfstudio.transforms_dict(K_NP, (H, W), T, ["a", "b"], ["da", "db"], depth_png_scale=scale)


# ---------------------------------------------------------------- export/colmap


def test_colmap_refuses_skew_bad_shapes_bad_colours_and_nothing_to_write(tmp_path):
    T = np.eye(4)[None]
    with pytest.raises(ValueError, match=re.escape("colmap_camera: K must be (3, 3), got (2, 3)")):
        colmap.colmap_camera(K_NP[:2], (H, W))
    skewed = K_NP.copy()
    skewed[0, 1] = 0.5
    with pytest.raises(ValueError, match=re.escape("colmap_camera: PINHOLE has no skew, K[0, 1] = 0.5")):
        colmap.colmap_camera(skewed, (H, W))
    with pytest.raises(ValueError, match=re.escape("T_wc must be (N, 4, 4) with N = 2 names, got (1, 4, 4)")):
        colmap.build_reconstruction(K_NP, (H, W), T, ["a.png", "b.png"])
    rgb_float = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 256.0]])
    out_of_range = "write_colmap: rgb must hold 0..255 colours, got values in [0.0, 256.0]"
    with pytest.raises(ValueError, match=re.escape(out_of_range)):
        colmap.write_colmap(tmp_path / "m", K_NP, (H, W), T, ["a.png"], np.zeros((2, 3)), rgb_float)
    with pytest.raises(ValueError, match="write_colmap: binary and text are both off; nothing to write"):
        colmap.write_colmap(tmp_path / "m", K_NP, (H, W), T, ["a.png"], binary=False)
    assert not (tmp_path / "m").exists()


def test_colmap_text_only_model_without_points_and_integer_colours(tmp_path):
    T = np.eye(4)[None]
    sparse = colmap.write_colmap(tmp_path / "txt", K_NP, (H, W), T, ["a.png"], binary=False, text=True)
    assert sorted(p.name for p in sparse.iterdir()) == [
        "cameras.txt", "frames.txt", "images.txt", "points3D.txt", "rigs.txt"
    ]  # fmt: skip
    rec = pycolmap.Reconstruction(str(sparse))
    assert rec.num_images() == 1 and rec.num_points3D() == 0
    # integer colours in 0..255 are taken as they are
    xyz = np.array([[1.0, 2.0, 3.0]])
    sparse = colmap.write_colmap(tmp_path / "bin", K_NP, (H, W), T, ["a.png"], xyz, np.array([[255, 0, 17]]))
    point = next(iter(pycolmap.Reconstruction(str(sparse)).points3D.values()))
    np.testing.assert_array_equal(point.color, [255, 0, 17])
    np.testing.assert_array_equal(point.xyz, xyz[0])


# ---------------------------------------------------------------- export/scene


_DROP = object()


def _folder(root, n=2, traj_fps=10.0, **meta_overrides):
    """A minimal finished reconstruction folder: n frames 0..n-1 timed at `traj_fps`, camera i at x = i mm;
    `meta_overrides` replace meta.json keys (`_DROP` removes one)."""
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb = np.zeros((H, W, 3), np.uint8)
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"{i:06d}.png"), rgb)
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), np.full((H, W), 100 + i, np.uint16))
    (root / "trajectory.txt").write_text("".join(f"{i / traj_fps:.6f} {i} 0 0 0 0 0 1\n" for i in range(n)))
    np.savetxt(root / "K.txt", K_NP)
    write_ply(root / "points.ply", np.array([[0.0, 0.0, 5.0], [1.0, 1.0, 6.0]]), np.full((2, 3), 9, np.uint8))
    meta = {"images": True, "fps": traj_fps, "image_size_hw": [H, W], "frames": n, "depth_png_scale": 10.0}
    meta.update(meta_overrides)
    meta = {k: v for k, v in meta.items() if v is not _DROP}
    (root / "meta.json").write_text(json.dumps(meta))
    return root


@pytest.mark.parametrize(
    "edit, error, message",
    [
        (lambda r: (r / "meta.json").write_text("{fps: 10"), ValueError, "meta.json: not valid JSON"),
        (lambda r: (r / "meta.json").write_text("[1, 2]"), ValueError, "meta.json: expected a JSON object"),
        (lambda r: (r / "K.txt").write_text("1 0 x\n0 1 0\n0 0 1\n"), ValueError, "K.txt: expected a 3x3 matrix of"),
        (lambda r: (r / "K.txt").write_text("1 0 0 0 1 0 0 0 1\n"), ValueError, "K.txt: expected a 3x3 matrix, got"),
        (lambda r: (r / "points.ply").unlink(), FileNotFoundError, "points.ply: missing points.ply (fused point"),
        (lambda r: (r / "trajectory.txt").write_text(""), DataError, "trajectory.txt: no poses"),
        (lambda r: (r / "images" / "000001.png").unlink(), FileNotFoundError, "missing 1 of 2 frames (e.g. 000001"),
        (lambda r: (r / "images" / "000000.png").write_bytes(b"x"), ValueError, "expected a 8x6 image (K's size), got"),
    ],
)
def test_a_broken_reconstruction_folder_names_the_file(tmp_path, edit, error, message):
    root = _folder(tmp_path / "rec")
    edit(root)
    with pytest.raises(error, match=re.escape(message)):
        scene.load_reconstruction_folder(root)


@pytest.mark.parametrize(
    "meta, message",
    [
        ({"fps": _DROP}, "meta.json: expected keys fps and image_size_hw"),
        ({"fps": 0}, "meta.json: expected a positive frame rate under fps, got 0"),
        ({"fps": "fast"}, "meta.json: expected a positive frame rate under fps, got 'fast'"),
        ({"frames": 3}, "meta.json says 3 frames, trajectory.txt has 2 lines"),
        ({"image_size_hw": [H, W + 1]}, "000000.png: expected a 9x6 image (K's size), got 8x6"),
    ],
)
def test_meta_json_disagreeing_with_the_files_is_named(tmp_path, meta, message):
    root = _folder(tmp_path / "rec", **meta)
    with pytest.raises(ValueError, match=re.escape(message)):
        scene.load_reconstruction_folder(root)


def test_timestamps_that_collide_at_the_declared_fps_are_refused(tmp_path):
    root = _folder(tmp_path / "rec", traj_fps=10.0, fps=1.0)
    with pytest.raises(ValueError, match=re.escape("timestamps x fps=1.0 give repeated frame indices")):
        scene.load_reconstruction_folder(root)  # t = 0.0 and 0.1 at 1 fps: both frame 0


def test_not_a_folder_and_a_single_format_string(tmp_path):
    with pytest.raises(FileNotFoundError, match=re.escape(f"{tmp_path / 'nope'}: not a folder")):
        scene.load_reconstruction_folder(tmp_path / "nope")
    assert scene.check_formats("colmap") == ["colmap"]
    assert scene.check_formats(" nerfstudio, colmap ") == ["nerfstudio", "colmap"]
    with pytest.raises(ValueError, match=re.escape("export: expected one or more of colmap, nerfstudio, got none")):
        scene.check_formats(",")
    written = scene.export_scene(_folder(tmp_path / "rec"), "nerfstudio")
    assert list(written) == ["nerfstudio"] and not (tmp_path / "rec" / "colmap").exists()


def test_a_missing_depth_png_drops_depth_from_transforms_json(tmp_path, caplog):
    root = _folder(tmp_path / "rec")
    (root / "depth" / "000001.png").unlink()
    with caplog.at_level(logging.WARNING, logger="endo3r.export.scene"):
        tf = json.loads(scene.export_scene(root, ["nerfstudio"])["nerfstudio"].read_text())
    assert "depth/000001.png missing (1 of 2 frames)" in caplog.text
    assert "depth_unit_scale_factor" not in tf and all("depth_file_path" not in fr for fr in tf["frames"])
    assert [fr["file_path"] for fr in tf["frames"]] == ["images/000000.png", "images/000001.png"]
    assert tf["ply_file_path"] == "points.ply"


def test_without_symlinks_the_colmap_model_is_still_complete(tmp_path, monkeypatch, caplog):
    root = _folder(tmp_path / "rec")

    def no_links(*args, **kwargs):
        raise OSError("operation not permitted")

    monkeypatch.setattr(scene.os, "symlink", no_links)
    with caplog.at_level(logging.WARNING, logger="endo3r.export.scene"):
        sparse = scene.export_scene(root, ["colmap"])["colmap"]
    assert "cannot link ../images (operation not permitted)" in caplog.text
    assert not (root / "colmap" / "images").exists()
    rec = pycolmap.Reconstruction(str(sparse))
    assert rec.num_images() == 2 and rec.num_points3D() == 2
    centres = sorted(img.projection_center()[0] for img in rec.images.values())
    np.testing.assert_allclose(centres, [0.0, 1.0], atol=1e-9)  # camera i at x = i mm


def test_an_empty_point_cloud_exports_an_empty_colmap_model(tmp_path):
    root = _folder(tmp_path / "rec")
    write_ply(root / "points.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    rec = pycolmap.Reconstruction(str(scene.export_scene(root, ["colmap"])["colmap"]))
    assert rec.num_points3D() == 0 and rec.num_images() == 2


def test_cli_bad_fps_exits_2_naming_the_key(tmp_path, capsys):
    root = _folder(tmp_path / "rec", fps=-5.0)
    with pytest.raises(SystemExit) as err:
        scene.main([str(root), "--to", "colmap"])
    assert err.value.code == 2
    assert "expected a positive frame rate under fps, got -5" in capsys.readouterr().err


# ---------------------------------------------------------------- frames


def test_frames_accept_a_torch_uint8_frame_and_hint_at_other_shapes():
    img = torch.arange(H * W * 3, dtype=torch.uint8).reshape(H, W, 3)
    np.testing.assert_array_equal(frames.as_rgb_frame(img), img.numpy())
    wrong = "frame 4: expected an RGB uint8 image (H, W, 3), got uint8 (6, 8, 2)"
    with pytest.raises(ValueError, match=re.escape(wrong)):
        frames.as_rgb_frame(np.zeros((H, W, 2), np.uint8), index=4)
    with pytest.raises(ValueError, match=re.escape("convert it to 8-bit RGB (H, W, 3)")):
        frames.as_rgb_frame(np.zeros((H, W, 2), np.uint8))


def test_frame_folders_with_only_dot_files_or_a_corrupt_image_and_non_videos(tmp_path):
    dots = tmp_path / "dots"
    dots.mkdir()
    cv2.imwrite(str(dots / "._0001.png"), np.zeros((H, W, 3), np.uint8))  # a macOS resource fork, not a frame
    with pytest.raises(ValueError, match=re.escape(f"{dots}: no images (.png, .jpg")):
        list(frames.iter_frames(dots))
    assert frames.frame_count(dots) == 0 and frames.source_fps(dots) is None
    bad = tmp_path / "bad"
    bad.mkdir()
    cv2.imwrite(str(bad / "1.png"), np.full((H, W, 3), 200, np.uint8))
    (bad / "2.png").write_bytes(b"not a png")
    it = frames.iter_frames(bad)
    assert next(it)[0, 0].tolist() == [200, 200, 200]
    with pytest.raises(ValueError, match=re.escape(f"{bad / '2.png'} (frame 1): not a readable image")):
        next(it)
    fake = tmp_path / "clip.mp4"
    fake.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match=re.escape(f"{fake}: OpenCV cannot open it as a video")):
        list(frames.iter_frames(fake))
    assert frames.source_fps(fake) is None and frames.frame_count(fake) is None


# ---------------------------------------------------------------- paths


def test_paths_cli_prints_and_copies_the_configs(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(paths.ENV_VAR, raising=False)
    src = paths.configs_dir()
    assert paths.main([]) == 0
    assert capsys.readouterr().out.strip() == f"{src}  (the source checkout's)"
    dest = tmp_path / "mine"
    assert paths.main(["--copy", str(dest)]) == 0
    assert f"export {paths.ENV_VAR}={dest}" in capsys.readouterr().out
    assert sorted(p.relative_to(dest) for p in dest.rglob("*")) == sorted(
        p.relative_to(src) for p in src.rglob("*") if "__pycache__" not in p.parts
    )
    assert paths.main(["--copy", str(dest)]) == 2  # not empty any more
    assert "expected a new or empty folder" in capsys.readouterr().err
    monkeypatch.setenv(paths.ENV_VAR, str(dest))
    assert paths.main([]) == 0
    assert capsys.readouterr().out.strip() == f"{dest}  (from {paths.ENV_VAR})"
    monkeypatch.setenv(paths.ENV_VAR, str(dest / "prepare.yaml"))
    assert paths.main([]) == 2
    assert f"but {dest / 'prepare.yaml'} is a file" in capsys.readouterr().err


def test_a_checkout_without_configs_falls_back_to_the_shipped_copy_or_names_both(tmp_path, monkeypatch):
    monkeypatch.delenv(paths.ENV_VAR, raising=False)
    pkg = tmp_path / "repo" / "endo3r"
    pkg.mkdir(parents=True)
    (tmp_path / "repo" / "pyproject.toml").write_text('[project]\nname = "endo3r"\n')
    tried = f"looked for {tmp_path / 'repo' / 'configs'}, {pkg / '_configs'}"
    with pytest.raises(FileNotFoundError, match=re.escape(tried)):
        paths.configs_source(pkg)
    (pkg / "_configs").mkdir()
    assert paths.configs_source(pkg) == (pkg / "_configs", "installed")
    # site-packages holds some other project's pyproject.toml, or none: not a checkout of this one
    (tmp_path / "repo" / "pyproject.toml").write_text('[project]\nname = "endo3r-tools"\n')
    assert paths.source_checkout(pkg) is None
    (tmp_path / "repo" / "pyproject.toml").unlink()
    assert paths.source_checkout(pkg) is None and paths.configs_source(pkg) == (pkg / "_configs", "installed")


def test_rescale_K_of_an_integer_K_is_not_truncated():
    from endo3r.geometry.camera import rescale_K

    K = torch.tensor([[100, 0, 63], [0, 100, 47], [0, 0, 1]])
    out = rescale_K(K, (128, 96), (64, 48))  # halve: fx 50, cx 0.5 * 63.5 - 0.5 = 31.25
    assert out.dtype == torch.float64
    assert out[0, 0].item() == 50.0 and out[0, 2].item() == 31.25 and out[1, 2].item() == 23.25


def test_report_of_a_file_says_it_is_a_file(tmp_path):
    from endo3r.evaluation.report import find_summaries

    f = tmp_path / "table.md"
    f.write_text("# not a summary\n")
    with pytest.raises(FileNotFoundError, match=r"table\.md: is a file, expected an evaluation output folder"):
        find_summaries(f)
