"""Edge cases of the raw-data adapters: the quirky layouts and malformed files a real download can have.

Each test builds the quirk on a small clip written in the dataset's layout and checks the exact outcome: a
DataError naming the file (and frame) and what was expected, a ValueError naming the option, or the right data.
"""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from _clips import H, T, W
from test_adapters import assert_stereo_equal, write_colmap, write_endovis

from endo3r.data import open_dataset
from endo3r.data._video import iter_video, split_stacked, write_video
from endo3r.data.endovis17 import read_calibration
from endo3r.data.layouts import write_layout
from endo3r.data.schema import BrokenSequence, DataError
from endo3r.data.synthetic import save_npz


def _write_rgb(path: Path, image: np.ndarray) -> None:
    assert cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def _broken_error(seq) -> str:
    """The message a sequence that failed at listing carries."""
    assert isinstance(seq, BrokenSequence), f"expected a BrokenSequence, got {type(seq).__name__}"
    return str(seq.error)


# --- EndoVis17 / 18: calibration text and frame folders ---------------------------------------------------


def test_endovis_calibration_text_quirks(clip, tmp_path):
    write_endovis(clip, tmp_path / "seq_1")
    calib = tmp_path / "seq_1" / "camera_calibration.txt"
    good = calib.read_text().splitlines()
    # Blank and comment-only lines are skipped; the values are those written.
    calib.write_text("\n".join(["// EndoVis stereo calibration", "", *good[:3], "   ", *good[3:]]) + "\n")
    stereo, size = read_calibration(calib)
    assert size == (W, H)
    assert_stereo_equal(stereo, clip.stereo)

    cases = [
        (["width 128"], r"line 1: 'width 128' is not 'key: values'"),
        (["Camera-0-F: 100.0 abc"], r"line 1: values of 'Camera-0-F' are not numbers"),
        (["Extrinsic-T: 1 2"], r"'Extrinsic-T' has 2 values, expected 3"),
        (["Camera-0-C: 64"], r"'Camera-0-C' has 1 values, expected 2"),
    ]
    for lines, message in cases:
        key = lines[0].split(":")[0].split()[0]
        calib.write_text("\n".join(lines + [ln for ln in good if not ln.startswith(key)]) + "\n")
        with pytest.raises(DataError, match=r"camera_calibration\.txt: " + message):
            read_calibration(calib)
    calib.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(DataError, match=r"camera_calibration\.txt: not a text file.*'key: values'"):
        read_calibration(calib)
    # Through the adapter the bad calibration fails its own sequence only, when that is read.
    write_endovis(clip, tmp_path / "seq_2")
    seqs = open_dataset("endovis18", tmp_path, {})
    assert [s.id for s in seqs] == ["seq_1", "seq_2"]
    assert "not a text file" in _broken_error(seqs[0])
    assert sum(1 for _ in seqs[1].frames()) == T


def test_endovis_folder_layout_errors(clip, tmp_path):
    root = tmp_path / "ev17"
    with pytest.raises(DataError, match=r"ev17: missing endovis17 root folder"):
        open_dataset("endovis17", root, {})
    root.mkdir()
    (root / "notes").mkdir()
    with pytest.raises(DataError, match=r"ev17: no sequence folders match 'instrument_dataset_\*'"):
        open_dataset("endovis17", root, {})
    with pytest.raises(ValueError, match=r"endovis17\.options\.crop: expected \[x, y, w, h\], got \[0, 0, 32\]"):
        open_dataset("endovis17", root, {"crop": [0, 0, 32]})

    for k in (1, 2, 10):
        write_endovis(clip, root / f"instrument_dataset_{k}")
    # Numeric order of the folder names; `sequences` keeps only the ones named.
    ids = [s.id for s in open_dataset("endovis17", root, {"crop": None})]
    assert ids == ["instrument_dataset_1", "instrument_dataset_2", "instrument_dataset_10"]
    (only,) = open_dataset("endovis17", root, {"crop": None, "sequences": ["instrument_dataset_10"]})
    assert only.id == "instrument_dataset_10" and len(only) == T
    with pytest.raises(DataError, match=r"no sequence folders match"):
        open_dataset("endovis17", root, {"sequences": ["instrument_dataset_7"]})

    shutil.rmtree(root / "instrument_dataset_1" / "left_frames")
    for p in (root / "instrument_dataset_2" / "left_frames").iterdir():
        p.rename(p.with_suffix(".jpg"))
    # A frame of another size than the calibration (no crop): named with its frame index.
    small = cv2.resize(clip.left[3], (W // 2, H // 2))
    _write_rgb(root / "instrument_dataset_10" / "left_frames" / "frame003.png", small)
    s1, s2, s10 = open_dataset("endovis17", root, {"crop": None})
    assert _broken_error(s1).endswith("instrument_dataset_1/left_frames: missing left frame folder")
    assert _broken_error(s2).endswith("instrument_dataset_2/left_frames: no frames match '*.png'")
    frames = s10.frames()
    for t in range(3):
        np.testing.assert_array_equal(next(frames).image, clip.left[t])
    with pytest.raises(
        DataError, match=rf"frame003\.png \(frame 3\): image is {W // 2}x{H // 2}, calibration is {W}x{H}"
    ):
        next(frames)


# --- Endomapper: COLMAP models ----------------------------------------------------------------------------


def test_endomapper_layout_and_model_errors(clip, tmp_path):
    import pycolmap

    root = tmp_path / "em"
    with pytest.raises(DataError, match=r"em: missing Endomapper root folder"):
        open_dataset("endomapper", root, {})
    with pytest.raises(ValueError, match=r"endomapper\.options\.scale_to_mm: expected > 0, got 0\.0"):
        open_dataset("endomapper", root, {"scale_to_mm": 0.0})
    (root / "no_model" / "images").mkdir(parents=True)
    with pytest.raises(DataError, match=r"em: no sequence folders with a COLMAP model in 'sparse/0'"):
        open_dataset("endomapper", root, {})

    write_colmap(clip, root / "good")
    (root / "unreadable" / "sparse" / "0").mkdir(parents=True)  # a model folder without the model files
    (root / "empty" / "sparse" / "0").mkdir(parents=True)
    pycolmap.Reconstruction().write(str(root / "empty" / "sparse" / "0"))
    # Two cameras in one sequence: the adapter's K would be wrong for half the frames.
    two = pycolmap.Reconstruction()
    for cam_id in (1, 2):
        cam = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[100.0, 100.0, 64, 48], camera_id=cam_id)
        two.add_camera_with_trivial_rig(cam)
        two.add_image_with_trivial_frame(
            pycolmap.Image(name=f"f{cam_id}.png", camera_id=cam_id, image_id=cam_id), pycolmap.Rigid3d()
        )
    (root / "two_cams" / "sparse" / "0").mkdir(parents=True)
    two.write(str(root / "two_cams" / "sparse" / "0"))

    seqs = {s.id: s for s in open_dataset("endomapper", root, {})}
    assert sorted(seqs) == ["empty", "good", "two_cams", "unreadable"]  # the folder without a model is not listed
    assert "unreadable/sparse/0: cannot read COLMAP model" in _broken_error(seqs["unreadable"])
    assert _broken_error(seqs["empty"]).endswith("empty/sparse/0: COLMAP model has no registered images")
    assert _broken_error(seqs["two_cams"]).endswith("images use 2 cameras [1, 2]; expected one per sequence")
    (good,) = open_dataset("endomapper", root, {"sequences": ["good"]})
    assert not isinstance(good, BrokenSequence) and len(good) == T

    # An image whose size differs from the COLMAP camera's.
    _write_rgb(root / "good" / "images" / "frame_0001.png", cv2.resize(clip.left[1], (W // 2, H // 2)))
    frames = good.frames()
    np.testing.assert_array_equal(next(frames).image, clip.left[0])
    with pytest.raises(
        DataError, match=rf"frame_0001\.png \(frame 1\): image is {W // 2}x{H // 2}, COLMAP camera says {W}x{H}"
    ):
        next(frames)


# --- Hamlyn: rectified image folders ----------------------------------------------------------------------


def test_hamlyn_layout_errors(clip_rect, tmp_path):
    root = tmp_path / "hamlyn"
    with pytest.raises(DataError, match=r"hamlyn: missing Hamlyn root folder"):
        open_dataset("hamlyn", root, {})
    root.mkdir()
    with pytest.raises(DataError, match=r"hamlyn: no sequence folders match 'rectified\*'"):
        open_dataset("hamlyn", root, {})
    for k in (1, 2, 3):
        write_layout(clip_rect, "hamlyn", root, index=k)
    (only,) = open_dataset("hamlyn", root, {"sequences": ["rectified02"]})
    assert only.id == "rectified02" and len(only) == T and only.meta["has_depth"]

    shutil.rmtree(root / "rectified01" / "image01")
    for p in (root / "rectified02" / "image01").iterdir():
        p.rename(p.with_suffix(".png"))
    (root / "rectified03" / "extrinsics.txt").unlink()
    shutil.rmtree(root / "rectified03" / "depth01")
    s1, s2, s3 = open_dataset("hamlyn", root, {"baseline_mm": 4.5})
    assert _broken_error(s1).endswith("rectified01/image01: missing left image folder")
    assert _broken_error(s2).endswith("rectified02/image01: no *.jpg images")
    # Without extrinsics the option's baseline is reported; without a depth folder frames have no depth.
    assert s3.baseline_mm == 4.5 and not s3.meta["has_depth"]
    assert all(f.depth_gt is None for f in s3.frames())


def test_hamlyn_without_intrinsics_file_takes_the_K_option_and_names_the_tracking_layout(clip_rect, tmp_path):
    # data.md lists intrinsics.txt for the tracking layout only: a depth-evaluation copy may have none
    seq_dir = write_layout(clip_rect, "hamlyn", tmp_path)
    K = np.loadtxt(seq_dir / "intrinsics.txt")
    (seq_dir / "intrinsics.txt").unlink()
    (seq,) = open_dataset("hamlyn", tmp_path, {})
    with pytest.raises(DataError, match=r"intrinsics\.txt: missing intrinsics file \(3x3 K\); set source\.options\.K="):
        list(seq.frames())
    (seq,) = open_dataset("hamlyn", tmp_path, {"K": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]})
    np.testing.assert_allclose(next(seq.frames()).K, K)
    with pytest.raises(ValueError, match=r"hamlyn\.options\.K: expected \[fx, fy, cx, cy\]"):
        open_dataset("hamlyn", tmp_path, {"K": [500.0, 500.0, 64.0]})
    (seq_dir / "image01").rename(seq_dir / "color")  # EDaM's tracking layout of the same data
    (seq,) = open_dataset("hamlyn", tmp_path, {"K": [1.0, 1.0, 0.0, 0.0]})
    assert _broken_error(seq).endswith("set source.options left_dir=color, depth_dir=depth, right_dir=''")


@pytest.mark.parametrize(
    "content,message",
    [
        ("100 0 64\n0 100 48\n", r"matrix of shape \(2, 3\), expected at least 3x3 finite numbers"),
        ("100 0 64\n0 nan 48\n0 0 1\n", r"matrix of shape \(3, 3\), expected at least 3x3 finite numbers"),
        ("0 0 64\n0 100 48\n0 0 1\n", r"not an intrinsics matrix: \[\[0\.0, 0\.0, 64\.0\]"),
        (b"\xff\xd8\xff\xe0 not text", r"malformed matrix file .*expected whitespace-separated numbers"),
    ],
)
def test_hamlyn_bad_intrinsics(clip_rect, tmp_path, content, message):
    seq_dir = write_layout(clip_rect, "hamlyn", tmp_path)
    path = seq_dir / "intrinsics.txt"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    (seq,) = open_dataset("hamlyn", tmp_path, {})
    with pytest.raises(DataError, match=r"rectified01/intrinsics\.txt: " + message):
        list(seq.frames())


def test_hamlyn_bad_extrinsics(clip_rect, tmp_path):
    seq_dir = write_layout(clip_rect, "hamlyn", tmp_path)
    (seq_dir / "extrinsics.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")  # R without T
    (seq,) = open_dataset("hamlyn", tmp_path, {})
    with pytest.raises(DataError, match=r"extrinsics\.txt: matrix of shape \(3, 3\), expected at least 3x4"):
        list(seq.frames())


def test_hamlyn_bad_frames(clip_rect, tmp_path):
    seq_dir = write_layout(clip_rect, "hamlyn", tmp_path)
    name = lambda t, ext: f"{t:010d}{ext}"  # noqa: E731
    _write_rgb(seq_dir / "image02" / name(1, ".jpg"), cv2.resize(clip_rect.right[1], (W // 2, H // 2)))
    (seq_dir / "depth01" / name(2, ".png")).write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    assert cv2.imwrite(str(seq_dir / "depth01" / name(3, ".png")), np.full((H, W), 40, np.uint8))
    assert cv2.imwrite(str(seq_dir / "depth01" / name(4, ".png")), np.full((H // 2, W), 40, np.uint16))
    (seq,) = open_dataset("hamlyn", tmp_path, {})
    frames = seq.frames()
    f0 = next(frames)
    assert f0.depth_gt.dtype == np.float32 and f0.depth_gt.shape == (H, W)
    expected = [
        (1, rf"image02/{name(1, '.jpg')} \(frame 1\): right image \({H // 2}, {W // 2}, 3\) differs from left"),
        (2, rf"depth01/{name(2, '.png')} \(frame 2\): cannot read depth PNG \(expected uint16 mm\)"),
        (3, rf"depth01/{name(3, '.png')} \(frame 3\): depth is uint8 \({H}, {W}\), expected single-channel uint16"),
        (4, rf"depth01/{name(4, '.png')} \(frame 4\): depth \({H // 2}, {W}\) differs from image \({H}, {W}\)"),
    ]
    for t, message in expected:
        frames = seq.frames()
        for _ in range(t):
            next(frames)
        with pytest.raises(DataError, match=message):
            next(frames)
        # Repair frame t so the next case reaches its own frame.
        shutil.copy(seq_dir / "image02" / name(0, ".jpg"), seq_dir / "image02" / name(t, ".jpg"))
        shutil.copy(seq_dir / "depth01" / name(0, ".png"), seq_dir / "depth01" / name(t, ".png"))


# --- SCARED: keyframe folders, calibration and per-frame files --------------------------------------------


@pytest.fixture
def scared_root(clip, tmp_path):
    root = tmp_path / "scared"
    write_layout(clip, "scared", root, index=1, archives=False)
    return root


def test_scared_listing_quirks(clip, scared_root, caplog):
    with pytest.raises(DataError, match=r"nowhere: missing SCARED root folder"):
        open_dataset("scared", scared_root.parent / "nowhere", {})
    kf = scared_root / "dataset_1" / "keyframe_1"
    # Keyframe 5 of the release is a single frame without a video: skipped, not failed.
    (scared_root / "dataset_1" / "keyframe_5").mkdir()
    with caplog.at_level("INFO", logger="endo3r.data.scared"):
        seqs = open_dataset("scared", scared_root, {})
    assert [s.id for s in seqs] == ["dataset1_keyframe1"]
    assert "keyframe_5: no data/rgb.mp4" in caplog.text
    with pytest.raises(DataError, match=r"no SCARED keyframe folders with data/rgb\.mp4 under dataset_\*/keyframe\*"):
        open_dataset("scared", scared_root, {"sequences": ["dataset1_keyframe5"]})
    (seq,) = open_dataset("scared", scared_root, {"sequences": ["dataset1_keyframe1"]})
    assert len(seq) == T
    # the underscore-less re-packaging (dataset1/keyframe1) lists under the same ids with the defaults
    (scared_root / "dataset_1" / "keyframe_5").rmdir()
    (scared_root / "dataset_1" / "keyframe_1").rename(scared_root / "dataset_1" / "keyframe1")
    (scared_root / "dataset_1").rename(scared_root / "dataset1")
    (seq,) = open_dataset("scared", scared_root, {"dataset_glob": "dataset*"})
    assert seq.id == "dataset1_keyframe1" and len(seq) == T
    (scared_root / "dataset1").rename(scared_root / "dataset_1")
    # both spellings in one folder: one id from two folders is refused, naming both, never one kept in silence
    shutil.copytree(scared_root / "dataset_1" / "keyframe1", kf)
    with pytest.raises(DataError, match=r"sequence id 'dataset1_keyframe1' from two folders, .*keyframe1 and .*"):
        open_dataset("scared", scared_root, {})
    shutil.rmtree(scared_root / "dataset_1" / "keyframe1")

    for p in (kf / "data" / "frame_data").iterdir():
        p.rename(p.with_name(p.name.replace("frame_data", "frame-data")))
    (seq,) = open_dataset("scared", scared_root, {})
    assert r"frame_data: no files match 'frame_data(\\d+)\\.json'" in _broken_error(seq)


def test_scared_calibration_and_json_quirks(clip, scared_root):
    kf = scared_root / "dataset_1" / "keyframe_1"
    calib = kf / "endoscope_calibration.yaml"
    good = calib.read_text()
    # A scalar where a matrix belongs (OpenCV asserts rather than returning None).
    calib.write_text(good.replace("K1:", "K1: 5\nK1_old:", 1))
    (seq,) = open_dataset("scared", scared_root, {})
    assert _broken_error(seq).endswith("endoscope_calibration.yaml: key K1 is not an OpenCV matrix")
    # The older M1 / M2 key names read the same as K1 / K2.
    calib.write_text(good.replace("K1:", "M1:").replace("K2:", "M2:"))
    (seq,) = open_dataset("scared", scared_root, {})
    assert_stereo_equal(seq.stereo, clip.stereo)

    calib.unlink()
    p0 = kf / "data" / "frame_data" / "frame_data000000.json"
    doc = json.loads(p0.read_text())
    p0.write_text(json.dumps({"camera-pose": doc["camera-pose"]}))
    (seq,) = open_dataset("scared", scared_root, {})
    message = _broken_error(seq)
    assert "frame_data000000.json: missing 'camera-calibration' object (expected keys KL, KR, DL, DR, R, T)" in message

    p2 = kf / "data" / "frame_data" / "frame_data000002.json"
    p2.write_text(json.dumps([1, 2, 3]))
    (seq,) = open_dataset("scared", scared_root, {})
    assert "frame_data000002.json (frame 2): missing 'camera-pose' (expected a 4x4" in _broken_error(seq)


def test_scared_point_map_of_the_wrong_shape(clip, scared_root):
    kf = scared_root / "dataset_1" / "keyframe_1"
    points = kf / "data" / "scene_points"
    xyz = tifffile.imread(points / "scene_points000001.tiff")
    assert xyz.shape == (2 * H, W, 3)
    # The left half alone is accepted; a depth-only map is not a point map.
    tifffile.imwrite(points / "scene_points000001.tiff", xyz[:H])
    tifffile.imwrite(points / "scene_points000002.tiff", xyz[:H, :, 2])
    (seq,) = open_dataset("scared", scared_root, {})
    frames = seq.frames()
    next(frames)
    f1 = next(frames)
    np.testing.assert_array_equal(f1.depth_gt, clip.depth[1])
    with pytest.raises(
        DataError, match=rf"scene_points:scene_points000002\.tiff \(frame 2\): point map has shape \({H}, {W}\)"
    ):
        next(frames)


# --- monocular videos and the video helpers ---------------------------------------------------------------


def test_video_helpers_bad_input(clip, tmp_path):
    with pytest.raises(DataError, match=r"gone\.mp4: missing video file"):
        next(iter_video(tmp_path / "gone.mp4"))
    with pytest.raises(ValueError, match="stride must be >= 1, got 0"):
        next(iter_video(tmp_path / "gone.mp4", stride=0))
    with pytest.raises(DataError, match=r"rig\.mp4: frame 3: stacked stereo frame has odd height 25"):
        split_stacked(np.zeros((25, 8, 3), np.uint8), Path("rig.mp4"), 3)
    left, right = split_stacked(np.concatenate([clip.left[0], clip.right[0]]), Path("rig.mp4"), 0)
    np.testing.assert_array_equal(left, clip.left[0])
    np.testing.assert_array_equal(right, clip.right[0])

    with pytest.raises(ValueError, match=r"odd\.mp4: mp4 needs even frame sizes, got 9x8"):
        write_video(tmp_path / "odd.mp4", [np.zeros((8, 9, 3), np.uint8)], 10.0)
    (tmp_path / "taken.mp4").mkdir()  # a folder in the way: OpenCV's writer cannot open the file
    with pytest.raises(OSError, match=r"taken\.mp4: cv2\.VideoWriter \(mp4v\) could not be opened"):
        write_video(tmp_path / "taken.mp4", [np.zeros((8, 8, 3), np.uint8)], 10.0)
    with pytest.raises(ValueError, match=r"none\.mp4: no frames to write"):
        write_video(tmp_path / "none.mp4", [], 10.0)
    with pytest.raises(ValueError, match=r"mixed\.mp4: frame 1 is 16x8, expected 8x8"):
        write_video(tmp_path / "mixed.mp4", [np.zeros((8, 8, 3), np.uint8), np.zeros((8, 16, 3), np.uint8)], 10.0)


def test_mono_root_errors(tmp_path):
    with pytest.raises(DataError, match=r"cholec: missing cholec80 dataset root folder"):
        open_dataset("cholec80", tmp_path / "cholec", {})
    (tmp_path / "cholec" / "videos").mkdir(parents=True)
    (tmp_path / "cholec" / "videos" / "video01.avi").write_bytes(b"")
    with pytest.raises(DataError, match=r"cholec: no videos match 'videos/video\*\.mp4' \(cholec80\)"):
        open_dataset("cholec80", tmp_path / "cholec", {})


# --- synthetic npz --------------------------------------------------------------------------------------------


def _members(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_synthetic_npz_listing_and_member_checks(clip, tmp_path):
    with pytest.raises(DataError, match=r"nowhere: missing synthetic dataset folder"):
        open_dataset("synthetic_npz", tmp_path / "nowhere", {})
    root = tmp_path / "syn"
    root.mkdir()
    with pytest.raises(DataError, match=r"syn: no clips match '\*\.npz'"):
        open_dataset("synthetic_npz", root, {})
    save_npz(clip, root / "a.npz")
    members = _members(root / "a.npz")
    np.savez(root / "b.npz", **{**members, "left": members["left"].astype(np.float32)})
    np.savez(root / "c.npz", **{**members, "right": members["right"][:-1]})
    (root / "d.npz").write_bytes(b"not a zip archive")
    objects = np.empty(T, dtype=object)
    objects[:] = list(members["timestamps"])
    np.savez(root / "e.npz", **{**members, "depth": objects.reshape(T, 1, 1).repeat(H, 1).repeat(W, 2)})

    with zipfile.ZipFile(root / "a.npz", "a") as zf:  # a file that is no array (notes added by hand) is ignored
        zf.writestr("README.txt", "rendered with seed 1")
    (a,) = open_dataset("synthetic_npz", root, {"sequences": ["a"]})
    assert len(a) == T and sum(1 for _ in a.frames()) == T
    assert a.files() == [root / "a.npz"]
    with pytest.raises(DataError, match=r"a\.npz: no member 'depth_pseudo' \(has \["):
        a.array("depth_pseudo")
    _, b, c, d, e = open_dataset("synthetic_npz", root, {})
    assert _broken_error(b).endswith(f"b.npz: 'left' is float32 ({T}, {H}, {W}, 3), expected uint8 (T, H, W, 3)")
    assert _broken_error(c).endswith(f"c.npz: 'right' has shape ({T - 1}, {H}, {W}, 3), expected ({T}, {H}, {W}, 3)")
    assert "d.npz: cannot read npz" in _broken_error(d)
    with pytest.raises(DataError, match=r"e\.npz: member depth\.npy holds Python objects, expected a numeric array"):
        next(e.frames())
    # listing checks what no frame read would: the right view's dtype, fps as one number
    for stem, bad, want in (
        ("f", {"right": members["right"].astype(np.uint16)}, "f.npz: 'right' is uint16, expected uint8 like 'left'"),
        ("g", {"fps": np.array(["fast"])}, "g.npz: 'fps' is <U4 (1,), expected one number"),
        ("h", {"fps": np.array([25.0, 30.0])}, "h.npz: 'fps' is float64 (2,), expected one number"),
    ):
        np.savez(root / f"{stem}.npz", **{**members, **bad})
        (seq,) = open_dataset("synthetic_npz", root, {"sequences": [stem]})
        assert _broken_error(seq).endswith(want), stem


def test_synthetic_npz_fortran_ordered_member_reads_the_same(clip, tmp_path):
    save_npz(clip, tmp_path / "src" / "clip.npz")
    members = _members(tmp_path / "src" / "clip.npz")
    (tmp_path / "f").mkdir()
    # np.savez keeps a Fortran-ordered array's layout (here: a transposed copy) in the .npy header.
    np.savez(tmp_path / "f" / "clip.npz", **{**members, "depth": np.asfortranarray(members["depth"])})
    (seq,) = open_dataset("synthetic_npz", tmp_path / "f", {})
    frames = list(seq.frames())
    assert len(frames) == T
    for f in frames:
        np.testing.assert_array_equal(f.depth_gt, clip.depth[f.index])
        np.testing.assert_array_equal(f.image, clip.left[f.index])


def _npy_bytes(array: np.ndarray, keep: int | None = None) -> bytes:
    """An .npy file of `array` (header + data), its data cut to `keep` bytes when given."""
    import io

    buf = io.BytesIO()
    np.lib.format.write_array(buf, array)
    data = buf.getvalue()
    header = len(data) - array.nbytes
    return data if keep is None else data[: header + keep]


@pytest.mark.parametrize("fortran", [False, True])
def test_synthetic_npz_member_shorter_than_its_header(clip, tmp_path, fortran):
    save_npz(clip, tmp_path / "src.npz")
    members = _members(tmp_path / "src.npz")
    left = np.asfortranarray(members["left"]) if fortran else members["left"]
    path = tmp_path / "syn" / "short.npz"
    path.parent.mkdir()
    # The header states T frames; the data stops inside frame 2 (a copy cut short, re-zipped with a valid CRC).
    with zipfile.ZipFile(path, "w") as zf:
        for name, array in members.items():
            keep = members["left"][0].nbytes * 2 + 10 if name == "left" else None
            zf.writestr(f"{name}.npy", _npy_bytes(left if name == "left" else array, keep))
    (seq,) = open_dataset("synthetic_npz", path.parent, {})
    assert not isinstance(seq, BrokenSequence) and len(seq) == T
    frames = seq.frames()
    if fortran:
        with pytest.raises(DataError, match=r"short\.npz: member left\.npy ends after \d+ of \d+ values"):
            next(frames)
    else:
        for t in range(2):
            np.testing.assert_array_equal(next(frames).image, clip.left[t])
        with pytest.raises(DataError, match=rf"short\.npz: member left\.npy ends inside row 2 of {T}"):
            next(frames)


def _corrupt_member(src: Path, dst: Path, member: str, where: str) -> None:
    """Copy an npz, flipping bytes of one member's stored data (compressed or not) at its start or its end."""
    data = bytearray(src.read_bytes())
    with zipfile.ZipFile(src) as zf:
        info = zf.getinfo(member)
    # Local file header: 30 fixed bytes, then the name and the extra field of that header.
    start = (
        info.header_offset
        + 30
        + len(info.filename.encode())
        + int.from_bytes(data[info.header_offset + 28 :][:2], "little")
    )
    span = (
        range(start + 2, start + 40)
        if where == "start"
        else range(start + info.compress_size - 40, start + info.compress_size - 4)
    )
    for k in span:
        data[k] ^= 0xFF
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(bytes(data))


def test_synthetic_npz_corrupt_compressed_data_is_a_data_error(clip, tmp_path):
    src = tmp_path / "src" / "clip.npz"
    save_npz(clip, src)
    # Damaged at the header of a big member: found when listing, and only that clip fails.
    _corrupt_member(src, tmp_path / "syn" / "a.npz", "left.npy", "start")
    shutil.copy(src, tmp_path / "syn" / "b.npz")
    a, b = open_dataset("synthetic_npz", tmp_path / "syn", {})
    assert "a.npz: cannot read npz" in _broken_error(a)
    assert sum(1 for _ in b.frames()) == T
    # Damaged inside the frame data: listing (headers only) passes, reading fails with the file named.
    _corrupt_member(src, tmp_path / "late" / "c.npz", "depth.npy", "end")
    (c,) = open_dataset("synthetic_npz", tmp_path / "late", {})
    assert not isinstance(c, BrokenSequence)
    with pytest.raises(DataError, match=r"c\.npz: cannot read npz"):
        list(c.frames())
    with pytest.raises(DataError, match=r"c\.npz: cannot read member 'depth'"):
        c.array("depth")
    # Damaged inside a member the listing reads whole (the poses, to check them rigid), past the first 4 KiB the
    # header read buffers: a 40-frame clip of 4x4 images, stored uncompressed, so only the zip's CRC tells.
    n = 40
    m = _members(src)
    long = {
        **m,
        "left": np.zeros((n, 4, 4, 3), np.uint8),
        "right": np.zeros((n, 4, 4, 3), np.uint8),
        "depth": np.ones((n, 4, 4), np.float32),
        "T_wc": np.repeat(np.eye(4)[None], n, axis=0),
        "timestamps": np.arange(n) / 10.0,
    }
    np.savez(tmp_path / "plain.npz", **long)
    _corrupt_member(tmp_path / "plain.npz", tmp_path / "poses" / "d.npz", "T_wc.npy", "end")
    (d,) = open_dataset("synthetic_npz", tmp_path / "poses", {})
    assert "d.npz: cannot read npz" in _broken_error(d)


def test_hamlyn_sequence_unpacked_one_level_deeper_is_read_from_the_inner_folder(clip_rect, tmp_path):
    # rectifiedNN.zip unpacked into its own folder: rectified01/rectified01/image01/... (EndoDAC maps one to the other)
    seq_dir = write_layout(clip_rect, "hamlyn", tmp_path / "flat")
    (flat,) = open_dataset("hamlyn", tmp_path / "flat", {})
    inner = tmp_path / "nested" / seq_dir.name / seq_dir.name
    shutil.copytree(seq_dir, inner)
    (seq,) = open_dataset("hamlyn", tmp_path / "nested", {})
    assert seq.id == flat.id and len(seq) == len(flat) and seq.baseline_mm == flat.baseline_mm
    a, b = next(seq.frames()), next(flat.frames())
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.depth_gt, b.depth_gt)


def test_scared_pre_processed_copy_gets_a_hint(tmp_path):
    # an EndoDAC-style export (frames as left/ image folders, no rgb.mp4) is no release: say what is read instead
    (tmp_path / "dataset_1" / "keyframe_1" / "data" / "left").mkdir(parents=True)
    with pytest.raises(DataError, match=r"no SCARED keyframe folders .*; this looks like a pre-processed copy"):
        open_dataset("scared", tmp_path, {})
