"""Review fixes of the real-data adapters: saturated depth is unknown (C3VD 65535, Hamlyn 300 mm), stereo baselines
must be millimetres (one shared range check), and Endomapper sequences are split where COLMAP left frames out."""

from __future__ import annotations

import configparser
import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import tifffile

from endo3r.data import open_dataset
from endo3r.data._common import (
    baseline_option_key,
    check_baseline_mm,
    check_baseline_range,
    frame_number,
)
from endo3r.data._frame_numbers import contiguous_runs
from endo3r.data._video import write_video
from endo3r.data.endovis17 import read_calibration as read_endovis_calibration
from endo3r.data.schema import BrokenSequence, DataError
from endo3r.data.stereomis import read_calibration as read_stereomis_calibration
from stages import make_source

# --- C3VD: the uint16 ceiling is "100 mm or farther" ---------------------------------------------------------------


def _c3vd(root: Path, depth: np.ndarray) -> Path:
    seq = root / "seq1"
    seq.mkdir(parents=True)
    h, w = depth.shape
    cv2.imwrite(str(seq / "0_color.png"), np.full((h, w, 3), 90, np.uint8))
    tifffile.imwrite(seq / "0000_depth.tiff", depth)
    (seq / "pose.txt").write_text(",".join(str(v) for v in np.eye(4).ravel()) + "\n")
    (seq / "calibration.ini").write_text("model = pinhole\nfx = 8\nfy = 8\ncx = 4.5\ncy = 3.5\n")
    return root


def test_c3vd_saturated_depth_is_unknown(tmp_path):
    raw = np.full((8, 10), 20000, np.uint16)
    raw[0] = 65535
    raw[1] = 0
    raw[2, :3] = 65534  # one below the ceiling: a real depth
    root = _c3vd(tmp_path / "c3vd", raw)
    (seq,) = open_dataset("c3vd", root, {})
    depth = next(seq.frames()).depth_gt
    assert np.all(depth[0] == 0.0) and np.all(depth[1] == 0.0)
    np.testing.assert_allclose(depth[3:], 20000 * 100.0 / 65535.0, rtol=1e-6)
    np.testing.assert_allclose(depth[2, :3], 65534 * 100.0 / 65535.0, rtol=1e-6)
    assert int((depth > 0).sum()) == 6 * 10  # rows 2..7
    # the old reading stays available
    (seq,) = open_dataset("c3vd", root, {"saturated_is_unknown": False})
    np.testing.assert_allclose(next(seq.frames()).depth_gt[0], 100.0, rtol=1e-6)


# --- Hamlyn: 300 mm saturation -------------------------------------------------------------------------------------


def _hamlyn(root: Path, depth: np.ndarray, extrinsics_T: list[float] | None = None) -> Path:
    seq = root / "rectified01"
    for d in ("image01", "image02", "depth01"):
        (seq / d).mkdir(parents=True)
    h, w = depth.shape
    for d in ("image01", "image02"):
        cv2.imwrite(str(seq / d / "0000000000.jpg"), np.zeros((h, w, 3), np.uint8))
    cv2.imwrite(str(seq / "depth01" / "0000000000.png"), depth)
    np.savetxt(seq / "intrinsics.txt", np.array([[10, 0, 5], [0, 10, 4], [0, 0, 1.0]]))
    if extrinsics_T is not None:
        np.savetxt(seq / "extrinsics.txt", np.hstack([np.eye(3), np.array(extrinsics_T)[:, None]]))
    return root


def test_hamlyn_depth_at_or_beyond_300mm_is_unknown(tmp_path):
    dep = np.full((8, 10), 80, np.uint16)
    dep[0] = 300
    dep[1] = 1000
    dep[2] = 299
    root = _hamlyn(tmp_path / "hamlyn", dep)
    (seq,) = open_dataset("hamlyn", root, {"baseline_mm": 5.0})
    depth = next(seq.frames()).depth_gt
    assert np.all(depth[:2] == 0.0) and np.all(depth[2] == 299.0) and np.all(depth[3:] == 80.0)
    (seq,) = open_dataset("hamlyn", root, {"baseline_mm": 5.0, "max_valid_mm": 2000.0})
    np.testing.assert_array_equal(next(seq.frames()).depth_gt, dep.astype(np.float32))
    with pytest.raises(ValueError, match=r"hamlyn\.options\.max_valid_mm: expected > 0, got 0\.0"):
        open_dataset("hamlyn", root, {"max_valid_mm": 0.0})


# --- stereo baselines must be mm -----------------------------------------------------------------------------------


def test_baseline_check_range_and_message():
    assert check_baseline_mm(4.2, "cal.yaml", "x.options.baseline_range_mm") == 4.2
    for bad in (0.0042, 0.42, 42.0, float("nan")):
        with pytest.raises(DataError, match=r"cal\.yaml: stereo baseline .* outside 1 \.\. 30 mm.*must be in mm"):
            check_baseline_mm(bad, "cal.yaml", "x.options.baseline_range_mm")
    assert check_baseline_mm(42.0, "cal.yaml", "k", (1.0, 50.0)) == 42.0
    # the range is checked once, where an adapter is built, and the parsed (min, max) passed on
    assert check_baseline_range([1, 50], "k") == (1.0, 50.0)
    with pytest.raises(ValueError, match=r"k: expected 0 <= min_mm <= max_mm"):
        check_baseline_range([30.0, 1.0], "k")
    with pytest.raises(ValueError, match=r"k: expected \[min_mm, max_mm\]"):
        check_baseline_range([1.0], "k")
    assert baseline_option_key("scared") == "source.options.baseline_range_mm (adapter scared)"


def _stereomis_ini(path: Path, T0: float) -> Path:
    cfg = configparser.ConfigParser()
    for s in ("StereoLeft", "StereoRight"):
        cfg[s] = {"res_x": "32", "res_y": "16", "fc_x": "30", "fc_y": "30", "cc_x": "16", "cc_y": "8"}
        cfg[s].update({f"kc_{i}": "0" for i in range(8)})
    cfg["StereoRight"].update({f"R_{i}": str(v) for i, v in enumerate(np.eye(3).ravel())})
    cfg["StereoRight"].update({"T_0": repr(T0), "T_1": "0", "T_2": "0"})
    with open(path, "w") as f:
        cfg.write(f)
    return path


def test_stereomis_baseline_in_metres_is_an_error(tmp_path):
    assert read_stereomis_calibration(_stereomis_ini(tmp_path / "mm.ini", -4.5)).baseline_mm == pytest.approx(4.5)
    metres = _stereomis_ini(tmp_path / "m.ini", -0.0045)
    named = r"source\.options\.baseline_range_mm \(adapter stereomis\)"
    with pytest.raises(DataError, match=r"m\.ini: stereo baseline 0\.0045 .*" + named):
        read_stereomis_calibration(metres)
    # through the adapter: the sequence is listed broken, naming the file; the option widens the range
    seq = tmp_path / "smis" / "P1"
    seq.mkdir(parents=True)
    _stereomis_ini(seq / "StereoCalibration.ini", -0.0045)
    write_video(seq / "v.mp4", [np.zeros((32, 32, 3), np.uint8)] * 2, 25.0)
    (seq / "groundtruth.txt").write_text("0 0 0 0 0 0 0 1\n0.04 0 0 0 0 0 0 1\n")
    (broken,) = open_dataset("stereomis", seq.parent, {})
    assert isinstance(broken, BrokenSequence) and "StereoCalibration.ini: stereo baseline" in str(broken.error)
    (ok,) = open_dataset("stereomis", seq.parent, {"baseline_range_mm": [0.001, 30.0]})
    assert not isinstance(ok, BrokenSequence) and ok.stereo.baseline_mm == pytest.approx(0.0045)
    with pytest.raises(ValueError, match=r"baseline_range_mm \(adapter stereomis\): expected \[min_mm, max_mm\]"):
        open_dataset("stereomis", seq.parent, {"baseline_range_mm": [1.0]})


def _scared(root: Path, T: list[float]) -> Path:
    kf = root / "dataset_1" / "keyframe_1"
    (kf / "data" / "frame_data").mkdir(parents=True)
    h, w = 16, 32
    write_video(kf / "data" / "rgb.mp4", [np.zeros((2 * h, w, 3), np.uint8)] * 2, 10.0)
    fs = cv2.FileStorage(str(kf / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    K = np.array([[30.0, 0, 16], [0, 30, 8], [0, 0, 1]])
    for k, v in {"M1": K, "M2": K, "D1": np.zeros((1, 5)), "D2": np.zeros((1, 5)), "R": np.eye(3)}.items():
        fs.write(k, v)
    fs.write("T", np.array(T, np.float64).reshape(3, 1))
    fs.release()
    for i in range(2):
        (kf / "data" / "frame_data" / f"frame_data{i:06d}.json").write_text(
            json.dumps({"camera-pose": np.eye(4).tolist()})
        )
    return root


def test_scared_baseline_in_metres_is_an_error(tmp_path):
    (good,) = open_dataset("scared", _scared(tmp_path / "mm", [-4.2, 0.0, 0.0]), {})
    assert not isinstance(good, BrokenSequence) and good.stereo.baseline_mm == pytest.approx(4.2)
    (bad,) = open_dataset("scared", _scared(tmp_path / "m", [-0.0042, 0.0, 0.0]), {})
    assert isinstance(bad, BrokenSequence)
    assert "endoscope_calibration.yaml: stereo baseline 0.0042" in str(bad.error)
    assert "source.options.baseline_range_mm (adapter scared)" in str(bad.error)
    assert "datasets.<id>.source.options.baseline_range_mm=" in str(bad.error)


def test_endovis_baseline_in_metres_is_an_error(tmp_path):
    lines = ["width: 32", "height: 16"]
    for cam in (0, 1):
        lines += [f"Camera-{cam}-F: 30 30", f"Camera-{cam}-C: 16 8", f"Camera-{cam}-K: 0 0 0 0 0"]
    path = tmp_path / "camera_calibration.txt"
    path.write_text("\n".join([*lines, "Extrinsic-Omega: 0 0 0", "Extrinsic-T: -4.4 0 0"]) + "\n")
    assert read_endovis_calibration(path)[0].baseline_mm == pytest.approx(4.4)
    path.write_text("\n".join([*lines, "Extrinsic-Omega: 0 0 0", "Extrinsic-T: -0.44 0 0 // cm"]) + "\n")
    with pytest.raises(DataError, match=r"camera_calibration\.txt: stereo baseline 0\.44 is outside"):
        read_endovis_calibration(path)


def test_hamlyn_baseline_in_metres_is_an_error(tmp_path):
    dep = np.full((8, 10), 80, np.uint16)
    (seq,) = open_dataset("hamlyn", _hamlyn(tmp_path / "a", dep, [-5.3, 0.0, 0.0]), {})
    assert seq.baseline_mm == pytest.approx(5.3)
    (seq,) = open_dataset("hamlyn", _hamlyn(tmp_path / "b", dep, [-0.0053, 0.0, 0.0]), {})
    assert isinstance(seq, BrokenSequence) and "extrinsics.txt: stereo baseline 0.0053" in str(seq.error)
    (seq,) = open_dataset("hamlyn", _hamlyn(tmp_path / "c", dep), {"baseline_mm": 0.0053})
    assert isinstance(seq, BrokenSequence) and "option hamlyn.options.baseline_mm: stereo baseline" in str(seq.error)


# --- Endomapper: unregistered frames split a sequence --------------------------------------------------------------

W, H = 16, 12


def _endomapper(root: Path, registered: list[int], on_disk: int, name: str = "frame_{:04d}.png") -> Path:
    """A PINHOLE COLMAP model registering the frames `registered` of `on_disk` images; frame i sits at x = i mm."""
    seq = root / "seq1"
    (seq / "sparse" / "0").mkdir(parents=True)
    (seq / "images").mkdir()
    for i in range(on_disk):
        cv2.imwrite(str(seq / "images" / name.format(i)), np.full((H, W, 3), 3 * i, np.uint8))
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[10, 10, 8, 6], camera_id=1)
    )
    for k, i in enumerate(registered):
        T_cw = np.eye(4)[:3]
        T_cw[0, 3] = -float(i)  # camera centre at x = i
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name.format(i), camera_id=1, image_id=k + 1), pycolmap.Rigid3d(T_cw)
        )
    rec.write(str(seq / "sparse" / "0"))
    return root


def test_endomapper_splits_at_unregistered_frames(tmp_path):
    root = _endomapper(tmp_path / "em", [0, 1, 2, 5, 6, 7, 8, 12], 13)
    seqs = open_dataset("endomapper", root, {"min_segment_frames": 2})
    assert [s.id for s in seqs] == ["seq1_0", "seq1_5"]  # the lone frame 12 is dropped
    assert [s.meta["source_frames"] for s in seqs] == [[0, 1, 2], [5, 6, 7, 8]]
    for s, first in zip(seqs, (0, 5)):
        assert s.meta["segment_of"] == "seq1" and len(s) == len(s.meta["image_names"])
        for f in s.frames():
            i = first + f.index
            assert f.image[0, 0, 0] == 3 * i
            np.testing.assert_allclose(f.T_wc[:3, 3], [i, 0, 0], atol=1e-12)
    # only a segment; and the default minimum (8 frames) drops every run
    (only,) = open_dataset("endomapper", root, {"min_segment_frames": 2, "sequences": ["seq1_5"]})
    assert only.id == "seq1_5" and len(only) == 4
    (broken,) = open_dataset("endomapper", root, {})
    assert isinstance(broken, BrokenSequence) and broken.id == "seq1"
    assert "every contiguous run of registered frames is shorter than min_segment_frames=8" in str(broken.error)
    assert "[3, 4, 1]" in str(broken.error)


def test_endomapper_without_gaps_is_one_sequence_of_any_length(tmp_path):
    (seq,) = open_dataset("endomapper", _endomapper(tmp_path / "a", [0, 1, 2], 3), {})
    assert seq.id == "seq1" and len(seq) == 3 and seq.meta["source_frames"] == [0, 1, 2]
    # every 5th video frame extracted: the step is 5, no gap; frame 15 missing is one
    (seq,) = open_dataset("endomapper", _endomapper(tmp_path / "b", [0, 5, 10], 11), {})
    assert seq.id == "seq1" and len(seq) == 3
    seqs = open_dataset("endomapper", _endomapper(tmp_path / "c", [0, 5, 10, 20, 25], 26), {"min_segment_frames": 1})
    assert [s.id for s in seqs] == ["seq1_0", "seq1_20"]
    # an explicit step: every second frame registered means a gap after each one
    seqs = open_dataset("endomapper", tmp_path / "a", {"frame_step": 1, "min_segment_frames": 1})
    assert [s.id for s in seqs] == ["seq1"]
    seqs = open_dataset("endomapper", tmp_path / "b", {"frame_step": 1, "min_segment_frames": 1})
    assert [s.id for s in seqs] == ["seq1_0", "seq1_5", "seq1_10"]
    with pytest.raises(ValueError, match=r"endomapper\.options\.min_segment_frames: expected >= 1, got 0"):
        open_dataset("endomapper", tmp_path / "a", {"min_segment_frames": 0})


def test_frame_numbers_and_runs():
    assert (
        frame_number("frame_000123.png") == 123 and frame_number("run2/f7.jpg") == 7 and frame_number("a.png") is None
    )
    runs, step = contiguous_runs([3, 4, 5, 9, 10, 11, 12])
    assert step == 1 and runs == [range(0, 3), range(3, 7)]
    assert contiguous_runs([7]) == ([range(0, 1)], 1)
    with pytest.raises(ValueError, match="strictly increasing"):
        contiguous_runs([1, 1])


# --- cache keys: the new options re-key the affected datasets --------------------------------------------------------


@pytest.mark.parametrize(
    ("adapter", "option", "other"),
    [
        ("c3vd", "saturated_is_unknown", False),
        ("hamlyn", "max_valid_mm", 1000.0),
        ("endomapper", "min_segment_frames", 2),
        ("scared", "baseline_range_mm", [0.5, 30.0]),
    ],
)
def test_new_options_enter_the_raw_fingerprint(tmp_path, adapter, option, other):
    info = make_source("d", {"adapter": adapter, "root": str(tmp_path), "options": {}}).fingerprint_info()
    assert option in info["options"]
    changed = make_source("d", {"adapter": adapter, "root": str(tmp_path), "options": {option: other}})
    assert changed.fingerprint_info() != info
