"""A reconstruction folder with one malformed file is refused with an error naming the file (and the meta.json key),
never exported into a bogus COLMAP camera or a transforms.json holding NaN; a cloud without colours that holds a
non-finite point, and an empty cloud, still export."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pycolmap
import pytest
from _gt_folder import H, W

from endo3r.data.schema import DataError
from endo3r.export.nerfstudio import transforms_dict, write_transforms
from endo3r.export.ply import read_ply, write_ply
from endo3r.export.scene import export_scene, load_reconstruction_folder


def _edit_meta(folder, **changes):
    meta = json.loads((folder / "meta.json").read_text())
    meta.update(changes)
    (folder / "meta.json").write_text(json.dumps(meta))


def _refused(folder, *words):
    """The export refuses `folder` with one error holding every word, and writes nothing."""
    with pytest.raises((ValueError, DataError)) as err:
        export_scene(folder)
    assert all(w in str(err.value) for w in words), str(err.value)
    assert not (folder / "transforms.json").exists() and not (folder / "colmap").exists()


@pytest.mark.parametrize(
    ("entry", "value", "what"),
    [
        ((0, 0), 0.0, "positive focal lengths, got fx = K[0, 0] = 0.0"),
        ((1, 1), -40.0, "fy = K[1, 1] = -40.0"),
        ((0, 2), np.nan, "finite intrinsics, got K[0, 2] = nan"),
        ((1, 2), np.inf, "K[1, 2] = inf"),
        ((2, 2), 2.0, "expected a last row [0, 0, 1], got [0.0, 0.0, 2.0]"),  # fx / 2 in pixels: another camera
    ],
)
def test_intrinsics_that_are_not_finite_or_have_no_positive_focal_are_refused(folder, entry, value, what):
    K = np.loadtxt(folder / "K.txt")
    K[entry] = value
    np.savetxt(folder / "K.txt", K)
    _refused(folder, "K.txt", what)


def test_a_non_finite_camera_position_is_refused_naming_its_trajectory_line(folder):
    lines = (folder / "trajectory.txt").read_text().splitlines()
    data = [i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
    fields = lines[data[1]].split()
    fields[2] = "nan"
    lines[data[1]] = " ".join(fields)
    (folder / "trajectory.txt").write_text("\n".join(lines) + "\n")
    _refused(folder, "trajectory.txt", f"line {data[1] + 1}", "finite")


def test_transforms_json_is_never_written_with_nan(tmp_path):
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, 0, 3] = np.nan
    content = transforms_dict(np.diag([50.0, 50.0, 1.0]), (H, W), T, ["a.png", "b.png"])
    with pytest.raises(ValueError, match="transforms.json"):
        write_transforms(tmp_path / "transforms.json", content)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("image_size_hw", [H], "[height, width]"),
        ("image_size_hw", f"{H}x{W}", "[height, width]"),
        ("image_size_hw", [H, 0], "[height, width]"),
        ("frames", "twelve", "number of frames"),
        ("frames", True, "number of frames"),
        ("depth_png_scale", "abc", "positive number"),
        ("depth_png_scale", 0, "positive number"),
    ],
)
def test_a_malformed_meta_json_key_is_named_with_what_was_expected(folder, key, value, expected):
    _edit_meta(folder, **{key: value})
    _refused(folder, "meta.json", key, expected)


def test_a_frame_count_that_disagrees_names_meta_json(folder):
    _edit_meta(folder, frames=5)
    _refused(folder, "meta.json", "5 frames", "3 lines")


def test_a_later_frame_of_another_size_is_refused_naming_it(folder):
    cv2.imwrite(str(folder / "images" / "000002.png"), np.zeros((H // 2, W // 2, 3), np.uint8))
    _refused(folder, "images/000002.png", f"{W}x{H}", f"{W // 2}x{H // 2}")


@pytest.mark.parametrize(
    ("png", "got"),
    [(np.zeros((H, W), np.uint8), f"{W}x{H}, 8-bit"), (np.zeros((H, W // 2), np.uint16), f"{W // 2}x{H}, 16-bit")],
)
def test_a_depth_png_that_is_not_16_bit_at_the_frames_size_is_refused_naming_it(folder, png, got):
    cv2.imwrite(str(folder / "depth" / "000001.png"), png)
    _refused(folder, "depth/000001.png", f"16-bit single-channel {W}x{H}", got)


def test_a_frame_that_is_no_png_is_refused_naming_it(folder):
    (folder / "images" / "000001.png").write_bytes(b"not a png at all, but long enough to hold a header")
    _refused(folder, "images/000001.png", "not a PNG")


def test_a_cloud_without_colours_with_a_non_finite_point_exports_its_finite_points(folder):
    xyz, _ = read_ply(folder / "points.ply")
    xyz = xyz.copy()
    xyz[0] = np.nan
    write_ply(folder / "points.ply", xyz)
    sparse = export_scene(folder, ["colmap"])["colmap"]
    assert pycolmap.Reconstruction(str(sparse)).num_points3D() == len(xyz) - 1


def test_an_empty_cloud_is_not_named_in_transforms_json(folder, caplog):
    write_ply(folder / "points.ply", np.zeros((0, 3), np.float32))
    caplog.set_level(logging.INFO)
    export_scene(folder, ["nerfstudio"])
    content = json.loads((folder / "transforms.json").read_text())
    assert "ply_file_path" not in content and len(content["frames"]) == 3
    assert any("points.ply" in r.getMessage() and "ply_file_path" in r.getMessage() for r in caplog.records)
    write_ply(folder / "points.ply", np.ones((2, 3), np.float32))  # a cloud again: named again
    export_scene(folder, ["nerfstudio"])
    assert json.loads((folder / "transforms.json").read_text())["ply_file_path"] == "points.ply"


def test_the_good_folder_loads(good):
    rec = load_reconstruction_folder(good)
    assert rec.size_hw == (H, W) and rec.has_depth_png and rec.indices.tolist() == [0, 1, 2]
