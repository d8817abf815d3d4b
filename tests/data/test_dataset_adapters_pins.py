"""Pins of the real-data adapters' units, conventions and refusals that the round trips cannot tell apart: the
synthetic clips have fx == fy, single-channel depth, comma-separated poses, well-formed files only and a baseline
along x, so a reader that swapped fx and fy, measured |T_x| instead of |T| or took a malformed file would still
pass them."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from _clips import H, W
from test_adapter_labels_review import _c3vd, _hamlyn, _scared, _stereomis_ini

from endo3r.data import open_dataset
from endo3r.data.c3vd import read_calibration as read_c3vd_calibration
from endo3r.data.c3vd import read_pose_file
from endo3r.data.endovis17 import read_calibration as read_endovis_calibration
from endo3r.data.layouts import write_layout
from endo3r.data.scared import ScaredDataset
from endo3r.data.schema import BrokenSequence, DataError
from endo3r.data.stereomis import StereoMisDataset, read_tum
from endo3r.data.stereomis import read_calibration as read_stereomis_calibration

# --- C3VD: pose.txt ------------------------------------------------------------------------------------------------


def _pose_line(T: np.ndarray, sep: str = ",") -> str:
    """One pose.txt line: the 4x4 written column-major, as C3VD stores it."""
    return sep.join(repr(float(v)) for v in T.T.ravel())


def _pose(tx: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    T[:3, 3] = [tx, 2.0, 3.0]
    return T


def test_c3vd_pose_file_reads_space_separated_lines_and_skips_blank_ones(tmp_path):
    """Both separators occur in C3VD-derived files, and an editor's trailing blank line is no pose."""
    path = tmp_path / "pose.txt"
    path.write_text(f"{_pose_line(_pose(1.0), ' ')}\n\n{_pose_line(_pose(5.0))}\n   \n")
    poses = read_pose_file(path)
    assert poses.shape == (2, 4, 4)
    np.testing.assert_allclose(poses[0], _pose(1.0), atol=1e-15)
    np.testing.assert_allclose(poses[1], _pose(5.0), atol=1e-15)


def test_c3vd_pose_file_refuses_a_wrong_count_and_a_non_rigid_pose(tmp_path):
    """A 17-value line is a broken file (DataError naming the line), not a numpy reshape error; a scaled
    rotation would turn every camera-to-world into a similarity, so it is refused where it is read."""
    path = tmp_path / "pose.txt"
    path.write_text(f"{_pose_line(_pose(1.0))}\n{_pose_line(_pose(1.0))},1.0\n")
    with pytest.raises(DataError, match=r"pose\.txt: line 2: 17 values, expected 16"):
        read_pose_file(path)
    scaled = _pose(1.0)
    scaled[:3, :3] *= 1.1
    path.write_text(f"{_pose_line(_pose(1.0))}\n{_pose_line(scaled)}\n")
    with pytest.raises(DataError, match=r"pose\.txt: line 2: rotation part is not a proper rotation"):
        read_pose_file(path)


# --- C3VD: calibration.ini -----------------------------------------------------------------------------------------


def test_c3vd_pinhole_calibration_keeps_fx_fy_cx_cy_apart_and_reads_every_dist_coefficient(tmp_path):
    path = tmp_path / "calibration.ini"
    path.write_text("\n\n[camera]\nmodel = pinhole\nfx = 80\nfy = 90\ncx = 31.5\ncy = 22.5\ndist = 0.1 -0.2 0 0 0.05\n")
    K, meta, omni = read_c3vd_calibration(path)
    # leading blank lines before the section header are not a second, header-less section
    np.testing.assert_array_equal(K, [[80.0, 0.0, 31.5], [0.0, 90.0, 22.5], [0.0, 0.0, 1.0]])
    assert omni is None and meta["camera_model"] == "pinhole"
    np.testing.assert_array_equal(meta["dist"], [0.1, -0.2, 0.0, 0.0, 0.05])
    path.write_text("model = pinhole\nfx = 80\nfy = 90\ncx = 31.5\ncy = 22.5\ndist = 0.1 x\n")
    with pytest.raises(DataError, match=r"calibration\.ini: 'dist' must be space-separated numbers"):
        read_c3vd_calibration(path)


def test_c3vd_omni_calibration_refuses_a_zero_a0_and_a_fractional_size(tmp_path):
    """a0 is the pinhole view's focal; a zero one has no view, a fractional width no pixel grid."""
    path = tmp_path / "calibration.ini"
    good = "width=32\nheight=24\ncx=15.5\ncy=11.5\na0=30\nc=1\nd=0\ne=0\n"
    path.write_text(good.replace("a0=30", "a0=0"))
    with pytest.raises(DataError, match=r"calibration\.ini: omnidirectional model needs a non-zero 'a0'"):
        read_c3vd_calibration(path)
    path.write_text(good.replace("width=32", "width=32.5"))
    with pytest.raises(DataError, match=r"calibration\.ini: 'width'/'height' must be whole pixel counts"):
        read_c3vd_calibration(path)


def test_c3vd_headless_calibration_errors_give_the_files_own_line_numbers(tmp_path):
    # the bare key = value file gets a section header before parsing: its errors must not count that line
    path = tmp_path / "calibration.ini"
    path.write_text("width=32\nheight=24\nthis line has no equals sign\n")
    with pytest.raises(DataError, match=r"malformed calibration INI \(line 3: 'this line has no equals sign'\)"):
        read_c3vd_calibration(path)


# --- C3VD: frames --------------------------------------------------------------------------------------------------


def _write_pinhole(seq: Path, fx: float, fy: float, cx: float, cy: float) -> None:
    (seq / "calibration.ini").write_text(f"model = pinhole\nfx = {fx}\nfy = {fy}\ncx = {cx}\ncy = {cy}\n")


def test_c3vd_range_depth_of_a_pinhole_camera_becomes_z_with_each_focal_on_its_axis(tmp_path):
    """z = range / sqrt(1 + x^2 + y^2) with x = (u - cx) / fx and y = (v - cy) / fy; fx != fy tells the axes apart."""
    raw = np.full((8, 10), 30000, np.uint16)
    root = _c3vd(tmp_path / "c3vd", raw)
    _write_pinhole(root / "seq1", 4.0, 8.0, 4.5, 3.5)
    (seq,) = open_dataset("c3vd", root, {"depth_is_range": True})
    depth = next(seq.frames()).depth_gt
    r = 30000 * 100.0 / 65535.0
    for v, u in ((0, 0), (7, 9), (2, 8)):
        x, y = (u - 4.5) / 4.0, (v - 3.5) / 8.0
        assert depth[v, u] == pytest.approx(r / np.sqrt(1 + x**2 + y**2), rel=1e-6)


def test_c3vd_depth_tiff_channels_dtype_shape_and_scale(tmp_path):
    """A 3-channel export repeating the value reads as its first channel; a float or mis-sized TIFF is refused
    naming the file and frame; `depth_scale_mm` sets the mm per unit."""
    raw = np.full((8, 10), 1000, np.uint16)
    root = _c3vd(tmp_path / "c3vd", raw)
    tiff = root / "seq1" / "0000_depth.tiff"
    tifffile.imwrite(tiff, np.repeat(raw[..., None], 3, axis=-1))
    (seq,) = open_dataset("c3vd", root, {"depth_scale_mm": 0.01})
    assert seq.meta["has_depth"]
    np.testing.assert_allclose(next(seq.frames()).depth_gt, 10.0, rtol=1e-6)
    for bad, what in ((raw.astype(np.float32), "float32 (8, 10)"), (raw[:4], "uint16 (4, 10)")):
        tifffile.imwrite(tiff, bad)
        (seq,) = open_dataset("c3vd", root, {})
        with pytest.raises(
            DataError, match=rf"0000_depth\.tiff \(frame 0\): depth is {re.escape(what)}, expected uint16"
        ):
            next(seq.frames())


def test_c3vd_colour_frames_must_match_the_poses_and_depth_is_optional(tmp_path):
    root = _c3vd(tmp_path / "c3vd", np.full((8, 10), 1000, np.uint16))
    seq_dir = root / "seq1"
    (seq_dir / "0000_depth.tiff").unlink()
    (seq,) = open_dataset("c3vd", root, {})
    assert not seq.meta["has_depth"] and next(seq.frames()).depth_gt is None
    # one colour image more than pose.txt has lines: the poses would pair with the wrong frames
    (seq_dir / "1_color.png").write_bytes((seq_dir / "0_color.png").read_bytes())
    (seq,) = open_dataset("c3vd", root, {})
    assert isinstance(seq, BrokenSequence)
    assert "1_color.png: more colour images than the 1 poses" in str(seq.error)
    # neither naming present: the error names the first naming tried for frame 0
    for p in seq_dir.glob("*_color.png"):
        p.unlink()
    (seq,) = open_dataset("c3vd", root, {})
    assert str(seq.error).endswith("seq1/0_color.png: missing colour image of frame 0")


def test_c3vd_K_option_needs_four_values(tmp_path):
    root = _c3vd(tmp_path / "c3vd", np.full((8, 10), 1000, np.uint16))
    with pytest.raises(ValueError, match=r"c3vd\.options\.K: expected \[fx, fy, cx, cy\], got \[8\.0, 8\.0, 4\.5\]"):
        open_dataset("c3vd", root, {"K": [8, 8, 4.5]})


# --- StereoMIS: StereoCalibration.ini, groundtruth.txt and the folder listing --------------------------------------


def _edit(path: Path, old: str, new: str) -> Path:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))
    return path


def test_stereomis_calibration_reads_all_eight_kc_and_refuses_a_bad_rig(tmp_path):
    """kc_0..kc_7 are OpenCV's rational model: kc_5..kc_7 must not be dropped. R must be a rotation, both views one
    size, and the baseline the distance between the optical centres |T| (a plausible T_x does not hide T_z)."""
    ini = _stereomis_ini(tmp_path / "a.ini", -4.5)
    _edit(ini, "kc_6 = 0", "kc_6 = 0.25")
    st = read_stereomis_calibration(ini)
    np.testing.assert_array_equal(st.dist_left, [0, 0, 0, 0, 0, 0, 0.25, 0])
    assert st.T.tolist() == [-4.5, 0.0, 0.0] and st.image_size == (32, 16)
    cases = [
        ("r_0 = 1.0", "r_0 = 1.5", r"\[StereoRight\] R_0\.\.R_8 is not a rotation matrix"),
        ("res_x = 32", "res_x = 64", r"left resolution \(64, 16\) differs from right \(32, 16\)"),
        ("t_2 = 0", "t_2 = 30.0", r"stereo baseline 30\.3\d* is outside 1 \.\. 30 mm"),
    ]
    for old, new, message in cases:
        bad = _edit(_stereomis_ini(tmp_path / "bad.ini", -4.5), old, new)
        with pytest.raises(DataError, match=r"bad\.ini: " + message):
            read_stereomis_calibration(bad)


def test_stereomis_groundtruth_refuses_extra_fields_and_a_step_back_in_time(tmp_path):
    """Nine fields are not a TUM line; a pose 40 ms earlier than the one before, or at the same time, is out of
    frame order (check-data wants strictly increasing timestamps too)."""
    path = tmp_path / "groundtruth.txt"
    path.write_text("0.0 0 0 0 0 0 0 1\n0.04 0 0 0 0 0 0 1 7\n")
    with pytest.raises(DataError, match=r"groundtruth\.txt: line 2: 9 fields, expected 8"):
        read_tum(path, 1000.0)
    path.write_text("0.0 0 0 0 0 0 0 1\n0.08 0 0 0 0 0 0 1\n0.04 0 0 0 0 0 0 1\n")
    with pytest.raises(
        DataError, match=r"groundtruth\.txt: timestamp 0\.04 of pose 2 is not later than 0\.08 of pose 1"
    ):
        read_tum(path, 1000.0)
    path.write_text("0.0 0 0 0 0 0 0 1\n0.04 0 0 0 0 0 0 1\n0.04 0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"timestamp 0\.04 of pose 2 is not later than 0\.04 of pose 1"):
        read_tum(path, 1000.0)


def test_stereomis_sequence_folder_checks(clip, tmp_path):
    """With sequences.txt: `sequences` still selects, and no other folder is reported skipped; a second video or a
    video of another size than the calibration breaks the sequence, naming it."""
    seq_dir = write_layout(clip, "stereomis", tmp_path, index=1)
    write_layout(clip, "stereomis", tmp_path, index=2)
    (tmp_path / "docs").mkdir()
    assert [s.id for s in open_dataset("stereomis", tmp_path, {"sequences": ["P2"]})] == ["P2"]
    assert StereoMisDataset(tmp_path).skipped_folders() == []
    shutil.copy(seq_dir / "video.mp4", seq_dir / "video_copy.mp4")
    seq, _ = open_dataset("stereomis", tmp_path, {})
    assert isinstance(seq, BrokenSequence) and "expected exactly one video matching '*.mp4'" in str(seq.error)
    (seq_dir / "video_copy.mp4").unlink()
    _edit(seq_dir / "StereoCalibration.ini", f"res_x = {W}", f"res_x = {W + 2}")
    _edit(seq_dir / "StereoCalibration.ini", f"res_x = {W}", f"res_x = {W + 2}")
    seq, _ = open_dataset("stereomis", tmp_path, {})
    assert isinstance(seq, BrokenSequence)
    assert f"video.mp4: {W}x{2 * H} stacked frames, expected {W + 2}x{2 * H}" in str(seq.error)


# --- Hamlyn: baseline, frame order, monocular use, intrinsics ------------------------------------------------------


def test_hamlyn_baseline_is_the_distance_between_the_optical_centres(tmp_path):
    """After rectification the baseline runs along x, so its length is |T| of the left -> right extrinsics, whatever
    frame the file expresses T in: T = (-3, -4, 0) mm is a 5 mm rig, not a 3 mm one (|T_x|)."""
    dep = np.full((8, 10), 80, np.uint16)
    (seq,) = open_dataset("hamlyn", _hamlyn(tmp_path / "h", dep, [-3.0, -4.0, 0.0]), {})
    assert seq.baseline_mm == pytest.approx(5.0, rel=1e-12)


def test_hamlyn_frames_follow_the_number_in_the_stem_and_a_blank_right_dir_is_monocular(tmp_path):
    """Unpadded stems sort as numbers (9 before 10); `right_dir: ''` reads the left view alone."""
    root = _hamlyn(tmp_path / "h", np.full((8, 10), 80, np.uint16), [-5.0, 0.0, 0.0])
    seq_dir = root / "rectified01"
    for sub in ("image01", "image02", "depth01"):
        for p in (seq_dir / sub).iterdir():
            p.unlink()
    for stem, grey in ((9, 60), (10, 100)):
        for sub in ("image01", "image02"):
            cv2.imwrite(str(seq_dir / sub / f"{stem}.jpg"), np.full((8, 10, 3), grey, np.uint8))
        cv2.imwrite(str(seq_dir / "depth01" / f"{stem}.png"), np.full((8, 10), 2 * grey, np.uint16))
    (seq,) = open_dataset("hamlyn", root, {"right_dir": ""})
    frames = list(seq.frames())
    assert [int(f.depth_gt[0, 0]) for f in frames] == [120, 200]
    assert abs(int(frames[0].image[4, 5, 0]) - 60) <= 2 and all(f.image_right is None for f in frames)


@pytest.mark.parametrize("K", ["10 0 5\n0 0 4\n0 0 1\n", "10 0 5\n0 -10 4\n0 0 1\n", "10 0 5\n0 10 4\n0 0 0\n"])
def test_hamlyn_refuses_intrinsics_without_a_positive_fy_or_a_homogeneous_row(tmp_path, K):
    root = _hamlyn(tmp_path / "h", np.full((8, 10), 80, np.uint16), [-5.0, 0.0, 0.0])
    (root / "rectified01" / "intrinsics.txt").write_text(K)
    (seq,) = open_dataset("hamlyn", root, {})
    assert isinstance(seq, BrokenSequence) and "intrinsics.txt: not an intrinsics matrix" in str(seq.error)


# --- EndoVis17 / 18: calibration separators, crop, frame order, name -----------------------------------------------


def _endovis_folder(seq_dir: Path, calibration: str, frames: list[str]) -> Path:
    """A sequence folder whose frame files only need to exist (listing reads the calibration, not the frames)."""
    for side in ("left_frames", "right_frames"):
        (seq_dir / side).mkdir(parents=True)
        for name in frames:
            (seq_dir / side / name).write_bytes(b"")
    (seq_dir / "camera_calibration.txt").write_text(calibration)
    return seq_dir


CALIBRATION = """width: 40
height: 30
Camera-0-F: 50.0, 51.0 // commas, as some exports write them
Camera-0-C: 20.0; 15.0
Camera-0-K: 0 0 0 0 0
Camera-1-F: 52.0 53.0
Camera-1-C: 21.0 14.0
Camera-1-K: 0 0 0 0 0
Extrinsic-Omega: 0 0 0
Extrinsic-T: -4.4 0 0
"""


def test_endovis_calibration_values_may_be_comma_or_semicolon_separated(tmp_path):
    path = tmp_path / "camera_calibration.txt"
    path.write_text(CALIBRATION)
    st, size = read_endovis_calibration(path)
    assert size == (40, 30)
    np.testing.assert_array_equal(st.K_left, [[50.0, 0.0, 20.0], [0.0, 51.0, 15.0], [0.0, 0.0, 1.0]])


def test_endovis_crop_moves_both_principal_points_and_frames_sort_by_number(tmp_path):
    """The crop's offset moves the right camera's principal point too (the pair is rectified from both); frame
    files with unpadded numbers keep their numeric order (frame9 before frame10)."""
    _endovis_folder(tmp_path / "instrument_dataset_1", CALIBRATION, ["frame10.png", "frame9.png"])
    (seq,) = open_dataset("endovis17", tmp_path, {"crop": [4, 3, 32, 24]})
    assert seq.stereo.image_size == (32, 24)
    np.testing.assert_allclose(seq.stereo.K_left[:2, 2], [16.0, 12.0])
    np.testing.assert_allclose(seq.stereo.K_right[:2, 2], [17.0, 11.0])
    assert [p.name for p in seq.left] == ["frame9.png", "frame10.png"]


def test_endovis18_is_its_own_dataset_with_its_own_folder_glob(tmp_path):
    """Ids, error messages and the baseline option name say endovis18; only `seq_*` folders are sequences."""
    (tmp_path / "sequences_notes").mkdir()
    _endovis_folder(tmp_path / "seq_3", CALIBRATION, ["frame000.png"])
    (seq,) = open_dataset("endovis18", tmp_path, {})
    assert (seq.dataset, seq.id) == ("endovis18", "seq_3")
    with pytest.raises(DataError, match=r"nowhere: missing endovis18 root folder"):
        open_dataset("endovis18", tmp_path / "nowhere", {})


# --- SCARED: point maps, frame data, timestamps, listing -----------------------------------------------------------


def _scared_points(root: Path, xyz: np.ndarray) -> Path:
    """Give the 2-frame, 16x32 SCARED keyframe of `_scared` the same scene-point TIFF for both frames."""
    points = root / "dataset_1" / "keyframe_1" / "data" / "scene_points"
    points.mkdir()
    for i in range(2):
        tifffile.imwrite(points / f"scene_points{i:06d}.tiff", xyz)
    return points


def test_scared_depth_is_the_left_z_with_unknown_behind_or_nan_pixels_and_frames_are_timed(tmp_path):
    """Z <= 0 or NaN is no surface (0 = unknown), never a negative depth; timestamps are frame index / fps."""
    root = _scared(tmp_path / "scared", [-4.2, 0.0, 0.0])
    xyz = np.zeros((32, 32, 3), np.float32)
    xyz[:16, :, 2] = 50.0
    xyz[0, 0, 2], xyz[0, 1, 2] = -7.0, np.nan
    xyz[16:, :, 2] = 99.0  # the right half: never the left depth
    _scared_points(root, xyz)
    (seq,) = open_dataset("scared", root, {})
    frames = list(seq.frames())
    depth = frames[0].depth_gt
    assert depth.shape == (16, 32) and depth[0, 0] == 0.0 and depth[0, 1] == 0.0
    assert np.all(depth.ravel()[2:] == 50.0)
    assert [f.timestamp for f in frames] == pytest.approx([0.0, 0.1])


def test_scared_refuses_a_point_map_of_another_width_and_a_frame_json_without_a_pose(tmp_path):
    root = _scared(tmp_path / "scared", [-4.2, 0.0, 0.0])
    _scared_points(root, np.ones((32, 30, 3), np.float32))
    (seq,) = open_dataset("scared", root, {})
    with pytest.raises(DataError, match=r"scene_points000000\.tiff \(frame 0\): point map has shape \(32, 30, 3\)"):
        next(seq.frames())
    frame1 = root / "dataset_1" / "keyframe_1" / "data" / "frame_data" / "frame_data000001.json"
    frame1.write_text('{"camera-calibration": {}}')
    (seq,) = open_dataset("scared", root, {})
    assert isinstance(seq, BrokenSequence)
    assert "frame_data000001.json (frame 1): missing 'camera-pose'" in str(seq.error)


def test_scared_refuses_an_odd_height_stacked_video(tmp_path, monkeypatch):
    """Left over right needs an even height; the container's size is all the adapter looks at, so it is faked."""
    import dataclasses

    import endo3r.data.scared as scared

    root = _scared(tmp_path / "scared", [-4.2, 0.0, 0.0])
    real = scared.video_info
    monkeypatch.setattr(scared, "video_info", lambda p: dataclasses.replace(real(p), height=33))
    (seq,) = open_dataset("scared", root, {})
    assert isinstance(seq, BrokenSequence) and "rgb.mp4: stacked stereo video has odd height 33" in str(seq.error)


def test_scared_frame_data_regex_group_one_is_the_frame_index(tmp_path):
    """A renamed frame-data set is read through the option's group 1 as the frame index."""
    root = _scared(tmp_path / "scared", [-4.2, 0.0, 0.0])
    frame_data = root / "dataset_1" / "keyframe_1" / "data" / "frame_data"
    pose = np.eye(4)
    pose[0, 3] = 5.0  # world -> camera of frame 1
    (frame_data / "frame_data000000.json").rename(frame_data / "fd_0.json")
    (frame_data / "frame_data000001.json").write_text(json.dumps({"camera-pose": pose.tolist()}))
    (frame_data / "frame_data000001.json").rename(frame_data / "fd_1.json")
    (seq,) = open_dataset("scared", root, {"frame_data_regex": r"fd_(\d+)\.json"})
    assert len(seq) == 2
    np.testing.assert_allclose(seq.T_wc[1][:3, 3], [-5.0, 0.0, 0.0])  # camera -> world: the inverse


def test_scared_skipped_folders_does_not_take_dataset1_for_a_prefix_of_dataset10(tmp_path):
    """Selecting `dataset10_keyframe1` reads dataset_10 only: the empty dataset_1 is not one of its folders."""
    (tmp_path / "dataset_1").mkdir()
    (tmp_path / "dataset_10" / "keyframe_1" / "data").mkdir(parents=True)
    (tmp_path / "dataset_10" / "keyframe_1" / "data" / "rgb.mp4").write_bytes(b"")
    assert ScaredDataset(tmp_path, {"sequences": ["dataset10_keyframe1"]}).skipped_folders() == []
    assert [p.name for p, _ in ScaredDataset(tmp_path, {}).skipped_folders()] == ["dataset_1"]
