"""`rectify` on Endomapper sequences with distorted COLMAP cameras: the fisheye image is undistorted to the pinhole
view of the output K, so known 3D points projected with K and T_wc land on the blobs rendered at their COLMAP fisheye
projections; a pincushion lens's unsourced border leaves valid_area; a PINHOLE camera's output is the plain resize."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from endo3r.backends.h5io import FramesH5
from endo3r.backends.undistort import colmap_undistort_maps
from endo3r.data import open_dataset
from endo3r.data.schema import ColmapCamera
from pipeline import UnitContext
from stages import rectify

LOG = logging.getLogger("test")
W, H = 320, 256  # raw COLMAP camera size
SCALE_TO_MM = 2.0
FISHEYE = [150.0, 150.0, 160.0, 128.0, -0.06, 0.012, 0.0, 0.0]  # fx fy cx cy k1 k2 k3 k4, COLMAP pixel centres


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


# COLMAP T_cw (world -> camera, model units) of the two frames: a turn and a shift between them.
T_CW = [np.eye(4), np.eye(4)]
T_CW[1][:3, :3] = rot("y", 4.0) @ rot("x", -3.0)
T_CW[1][:3, 3] = [1.5, -0.8, 0.6]


def points_world() -> np.ndarray:
    """(N, 3) world points (model units) spread over the view out to the outer fisheye field, 40-55 units away."""
    ang = np.radians(np.arange(0, 360, 45))
    dirs = [np.array([0.0, 0.0, 1.0])]
    for tan_r in (0.35, 0.7):
        dirs += [np.array([tan_r * np.cos(a), tan_r * np.sin(a) * 0.8, 1.0]) for a in ang]
    depth = 40.0 + 15.0 * np.linspace(0, 1, len(dirs))
    return np.stack(dirs) * depth[:, None]


def render_blobs(centres: np.ndarray, w: int, h: int, sigma: float = 1.6) -> np.ndarray:
    """RGB uint8 image of Gaussian blobs centred at `centres` (N, 2) (OpenCV pixel centres)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    img = np.zeros((h, w))
    for x, y in centres:
        img += np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * sigma**2))
    g = np.clip(np.rint(250.0 * img), 0, 255).astype(np.uint8)
    return np.dstack([g, g, g])


def blob_centroids(img: np.ndarray, min_dn: int = 4) -> np.ndarray:
    """(M, 2) intensity-weighted centroids of the connected bright regions of an RGB image."""
    g = img[..., 0].astype(np.float64)
    n, labels = cv2.connectedComponents((g >= min_dn).astype(np.uint8), connectivity=8)
    v, u = np.mgrid[: g.shape[0], : g.shape[1]]
    out = []
    for k in range(1, n):
        m = labels == k
        wgt = g[m]
        out.append([(u[m] * wgt).sum() / wgt.sum(), (v[m] * wgt).sum() / wgt.sum()])
    return np.array(out)


def write_sequence(root: Path, model: str, params: list[float], images: list[np.ndarray] | None = None) -> Path:
    """An Endomapper-layout sequence (COLMAP model + images) with one camera and the poses T_CW."""
    seq = root / "seq_a"
    (seq / "sparse" / "0").mkdir(parents=True)
    (seq / "images").mkdir()
    cam = pycolmap.Camera(model=model, width=W, height=H, params=params, camera_id=1)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    X = points_world()
    for t, T_cw in enumerate(T_CW):
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=f"f{t}.png", camera_id=1, image_id=t + 1), pycolmap.Rigid3d(T_cw[:3])
        )
        if images is None:
            Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
            img = render_blobs(np.asarray(cam.img_from_cam(Xc)) - 0.5, W, H)  # COLMAP -> OpenCV pixel centres
        else:
            img = images[t]
        cv2.imwrite(str(seq / "images" / f"f{t}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    rec.write(str(seq / "sparse" / "0"))
    return root


def run_rectify(root: Path, out: Path, width: int, height: int) -> FramesH5:
    (seq,) = open_dataset("endomapper", root, {"scale_to_mm": SCALE_TO_MM})
    out.mkdir(parents=True)
    p = rectify.Params(width=width, height=height, fov=False)
    rectify.run_unit(UnitContext("endomapper", seq.id, p, None, out, {"raw": seq}, LOG))
    return FramesH5(out / "rectify.h5")


def project(K: np.ndarray, T_wc: np.ndarray, X_world_mm: np.ndarray) -> np.ndarray:
    T_cw = np.linalg.inv(T_wc)
    Xc = X_world_mm @ T_cw[:3, :3].T + T_cw[:3, 3]
    return (Xc[:, :2] / Xc[:, 2:]) @ K[:2, :2].T + K[:2, 2]


def match_error(found: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """Distance from each expected point to the nearest found centroid (one centroid per point required)."""
    assert len(found) == len(expected)
    d = np.linalg.norm(found[None] - expected[:, None], axis=-1)
    assert len(set(d.argmin(axis=1))) == len(expected)
    return d.min(axis=1)


def test_fisheye_sequence_is_undistorted_to_the_output_K(tmp_path):
    root = write_sequence(tmp_path / "raw", "OPENCV_FISHEYE", FISHEYE)
    out = run_rectify(root, tmp_path / "rect", 160, 128)
    K = np.asarray(out.attrs["K"], np.float64)
    assert out.attrs["undistorted"] == "OPENCV_FISHEYE" and "omni" not in out.attrs
    # World = frame 0's camera (COLMAP's T_cw[0] is the identity), in mm.
    X0 = (points_world() @ T_CW[0][:3, :3].T + T_CW[0][:3, 3]) * SCALE_TO_MM
    for t in range(len(T_CW)):
        expected = project(K, out.read("T_wc", t), X0)
        err = match_error(blob_centroids(out.read("left", t)), expected)
        # Centroids of resampled Gaussian blobs: measured max ~0.05 working px; 0.25 leaves room for the lens's
        # second-order change of blob shape and uint8 rounding, and is far below the 28 px of the old behaviour.
        assert err.max() < 0.25, (t, err)
    # A barrel lens at the same focal covers the whole pinhole view.
    assert out.read("valid_area", 0).all()


def test_the_distortion_is_large_enough_to_matter(tmp_path):
    # The raw fisheye image read as a pinhole with the same K (the pre-fix behaviour) misses the outer blobs by
    # pixels: the test above would fail without undistortion.
    cam = pycolmap.Camera(model="OPENCV_FISHEYE", width=W, height=H, params=FISHEYE)
    raw = render_blobs(np.asarray(cam.img_from_cam(points_world())) - 0.5, W, H)
    K = np.asarray(cam.calibration_matrix()) - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    err = match_error(blob_centroids(raw), project(K, np.eye(4), points_world()))
    assert err.max() > 8.0


def test_pincushion_border_without_source_leaves_valid_area(tmp_path):
    params = [150.0, 160.0, 128.0, 0.25]  # SIMPLE_RADIAL f cx cy k: pincushion, corners have no raw pixel
    root = write_sequence(tmp_path / "raw", "SIMPLE_RADIAL", params, [np.full((H, W, 3), 120, np.uint8)] * 2)
    out = run_rectify(root, tmp_path / "rect", 160, 128)
    area = out.read("valid_area", 0)
    assert out.attrs["undistorted"] == "SIMPLE_RADIAL"
    assert area[64, 80] and not area[0, 0] and not area[-1, -1]
    # Every valid pixel holds the raw grey level; the unsourced ones are black (remap's constant border).
    left = out.read("left", 0)[..., 0]
    assert (left[area] == 120).mean() > 0.99 and (left[~area] < 120).all()
    # The corner's raw source, from the SIMPLE_RADIAL equations: r_d = r (1 + k r^2) must exceed the image.
    # Working pixel (0, 0) is raw pinhole pixel (0.5, 0.5) (pixel centres, x0.5); OpenCV principal point 159.5, 127.5.
    x, y = (0.5 - 159.5) / 150.0, (0.5 - 127.5) / 150.0
    r2 = x * x + y * y
    assert 150.0 * x * (1 + 0.25 * r2) + 159.5 < 0 and 150.0 * y * (1 + 0.25 * r2) + 127.5 < 0


def test_pinhole_camera_output_is_the_plain_resize(tmp_path):
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in T_CW]
    root = write_sequence(tmp_path / "raw", "PINHOLE", [150.0, 140.0, 160.0, 128.0], images)
    out = run_rectify(root, tmp_path / "rect", 160, 128)
    assert "undistorted" not in out.attrs and out.attrs["kind"] == "mono"
    for t in range(len(T_CW)):
        expect = cv2.resize(images[t], (160, 128), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(out.read("left", t), expect)
    # COLMAP centre (160, 128) -> OpenCV 159.5, 127.5 -> x0.5 by pixel centres: (159.5 + 0.5) * 0.5 - 0.5.
    K = np.array([[75.0, 0.0, 79.5], [0.0, 70.0, 63.5], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(np.asarray(out.attrs["K"]), K)
    assert out.read("valid_area", 0).all()


def test_colmap_maps_valid_equals_the_stored_coverage(tmp_path):
    params = [150.0, 160.0, 128.0, 0.25]
    root = write_sequence(tmp_path / "raw", "SIMPLE_RADIAL", params, [np.full((H, W, 3), 90, np.uint8)] * 2)
    out = run_rectify(root, tmp_path / "rect", W, H)  # working = raw size: coverage is stored unresized
    cam = ColmapCamera("SIMPLE_RADIAL", W, H, tuple(params))
    K = np.array([[150.0, 0.0, 159.5], [0.0, 150.0, 127.5], [0.0, 0.0, 1.0]])
    _, _, valid = colmap_undistort_maps(cam, K, (W, H))
    np.testing.assert_array_equal(out.read("valid_area", 0), valid)


@pytest.mark.parametrize("model", ["OPENCV_FISHEYE"])
def test_image_of_wrong_size_is_a_data_error(tmp_path, model):
    from endo3r.data.schema import DataError

    root = write_sequence(tmp_path / "raw", model, FISHEYE, [np.zeros((H, W, 3), np.uint8)] * 2)
    (seq,) = open_dataset("endomapper", root, {})
    first = next(seq.frames())
    first.image = first.image[:, :-2]
    und = rectify._Undistorter(seq, first, seq.raw_camera())
    with pytest.raises(DataError, match=r"frame 0: image is \(318, 256\), the OPENCV_FISHEYE model is for"):
        und(first)
