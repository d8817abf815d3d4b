"""The numpy points3D writer of `endo3r.export.colmap`: checked byte for byte against pycolmap's own writer (points
added one by one), against COLMAP's documented binary layout parsed by hand, and read back with pycolmap."""

from __future__ import annotations

import filecmp
import struct
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from endo3r.export import colmap
from endo3r.export.colmap import build_reconstruction, write_colmap, write_points3D_binary, write_points3D_text

H, W = 48, 64
FILES = ("cameras", "images", "points3D", "rigs", "frames")


def _scene(n_points: int, seed: int = 0):
    """K, three camera-to-world poses, their names, and a cloud with awkward values (tiny, huge, -0.0, colour 0/255)."""
    rng = np.random.default_rng(seed)
    K = np.array([[55.0, 0, 31.5], [0, 57.0, 23.5], [0, 0, 1]])
    T_wc = np.stack([np.eye(4)] * 3)
    for i, T in enumerate(T_wc):
        a = 0.2 * i
        T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        T[:3, 3] = [3.0 * i, -1.0, 0.5 * i]
    xyz = rng.normal(0, 40, (n_points, 3))
    rgb = rng.integers(0, 256, (n_points, 3)).astype(np.uint8)
    if n_points >= 4:
        xyz[:4] = [[1e-9, -1e12, -0.0], [0.1, 1 / 3, 2.0**-30], [123456.789, -7.0, 50.0], [np.pi, np.e, -1e-300]]
        rgb[:2] = [[0, 0, 0], [255, 255, 255]]
    return K, T_wc, [f"{i:06d}.png" for i in range(3)], xyz, rgb


def _reference(path: Path, K, T_wc, names, xyz, rgb) -> Path:
    """The model as pycolmap writes it, the points added one at a time (the path the fast writer replaces)."""
    path.mkdir(parents=True)
    rec = build_reconstruction(K, (H, W), T_wc, names, xyz, rgb)
    rec.write_binary(str(path))
    rec.write_text(str(path))
    return path


@pytest.mark.parametrize("n_points", [0, 1, 300])
def test_fast_model_is_byte_identical_to_pycolmaps_one_by_one_model(tmp_path, n_points):
    K, T_wc, names, xyz, rgb = _scene(n_points)
    ref = _reference(tmp_path / "ref", K, T_wc, names, xyz, rgb)
    fast = write_colmap(tmp_path / "fast", K, (H, W), T_wc, names, xyz, rgb, binary=True, text=True)
    for stem in FILES:
        for ext in (".bin", ".txt"):
            assert filecmp.cmp(ref / (stem + ext), fast / (stem + ext), shallow=False), stem + ext
    assert sorted(p.name for p in fast.iterdir()) == sorted(p.name for p in ref.iterdir())


def test_fast_model_reads_back_with_the_same_points_cameras_and_images(tmp_path):
    K, T_wc, names, xyz, rgb = _scene(500, seed=1)
    ref = build_reconstruction(K, (H, W), T_wc, names, xyz, rgb)
    for text in (False, True):
        out = write_colmap(tmp_path / f"m{text}", K, (H, W), T_wc, names, xyz, rgb, binary=not text, text=text)
        rec = pycolmap.Reconstruction(str(out))
        assert rec.num_points3D() == len(xyz) and sorted(rec.point3D_ids()) == list(range(1, len(xyz) + 1))
        for pid, p in rec.points3D.items():  # ids are 1..P in the order given, exact float64 positions
            np.testing.assert_array_equal(p.xyz, xyz[pid - 1])
            np.testing.assert_array_equal(p.color, rgb[pid - 1])
            assert p.track.length() == 0 and p.error == ref.point3D(pid).error == -1.0
        assert rec.num_cameras() == 1 and rec.num_images() == len(names) == rec.num_reg_images()
        cam, cam_ref = rec.camera(1), ref.camera(1)
        assert cam.model_name == cam_ref.model_name == "PINHOLE" and (cam.width, cam.height) == (W, H)
        np.testing.assert_array_equal(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
        for image_id, T in enumerate(T_wc, start=1):
            img = rec.image(image_id)
            assert img.name == ref.image(image_id).name == names[image_id - 1]
            np.testing.assert_allclose(img.cam_from_world().matrix(), np.linalg.inv(T)[:3], atol=1e-12)


def test_points3D_bin_follows_colmaps_documented_layout(tmp_path):
    """Parsed with struct from the documentation: uint64 count; per point uint64 id, 3 x float64 xyz, 3 x uint8 rgb,
    float64 error, uint64 track length (then that many uint32 pairs)."""
    _, _, _, xyz, rgb = _scene(7, seed=2)
    data = write_points3D_binary(tmp_path / "points3D.bin", xyz, rgb).read_bytes()
    (count,) = struct.unpack_from("<Q", data, 0)
    assert count == 7
    at = 8
    for i in range(count):
        pid, x, y, z, r, g, b, err, track = struct.unpack_from("<Q3d3BdQ", data, at)
        at += struct.calcsize("<Q3d3BdQ") + 8 * track
        assert pid == i + 1 and (x, y, z) == tuple(xyz[i]) and (r, g, b) == tuple(rgb[i])
        assert err == -1.0 and track == 0
    assert at == len(data) == 8 + 7 * 51


def test_points3D_txt_reads_back_exactly_and_streams_in_chunks(tmp_path, monkeypatch):
    monkeypatch.setattr(colmap, "_TEXT_CHUNK", 3)  # several chunks and a short last one
    _, _, _, xyz, rgb = _scene(11, seed=3)
    lines = write_points3D_text(tmp_path / "points3D.txt", xyz, rgb).read_text().splitlines()
    assert lines[2] == "# Number of points: 11, mean track length: 0"
    rows = [ln.split() for ln in lines[3:]]
    assert len(rows) == 11 and all(len(r) == 8 for r in rows)
    np.testing.assert_array_equal([int(r[0]) for r in rows], np.arange(1, 12))
    np.testing.assert_array_equal(np.array([r[1:4] for r in rows], float), xyz)  # 17 digits: float64 round trip
    np.testing.assert_array_equal(np.array([r[4:7] for r in rows], int), rgb)
    assert {r[7] for r in rows} == {"-1"}


def test_default_colour_is_grey_and_bad_points_are_refused_before_anything_is_written(tmp_path):
    K, T_wc, names, xyz, _ = _scene(5)
    rec = pycolmap.Reconstruction(str(write_colmap(tmp_path / "grey", K, (H, W), T_wc, names, xyz)))
    assert all(tuple(p.color) == (128, 128, 128) for p in rec.points3D.values())
    with pytest.raises(ValueError, match=r"xyz must be \(P, 3\)"):
        write_colmap(tmp_path / "bad", K, (H, W), T_wc, names, xyz[:, :2])
    with pytest.raises(ValueError, match="rgb must be"):
        write_colmap(tmp_path / "bad", K, (H, W), T_wc, names, xyz, np.zeros((4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"0\.\.255"):
        write_colmap(tmp_path / "bad", K, (H, W), T_wc, names, xyz, np.full((5, 3), 300))
    assert not (tmp_path / "bad").exists() and not (tmp_path / "bad.partial").exists()


def test_an_interrupted_export_leaves_the_previous_model_in_place(tmp_path, monkeypatch):
    K, T_wc, names, xyz, rgb = _scene(20)
    sparse = write_colmap(tmp_path / "0", K, (H, W), T_wc, names, xyz[:10], rgb[:10])
    before = {p.name: p.read_bytes() for p in sparse.iterdir()}

    def crash(path, *args):
        Path(path).write_bytes(b"half")
        raise OSError("disk full")

    monkeypatch.setattr(colmap, "write_points3D_binary", crash)
    with pytest.raises(OSError, match="disk full"):
        write_colmap(sparse, K, (H, W), T_wc, names, xyz, rgb)
    assert {p.name: p.read_bytes() for p in sparse.iterdir()} == before  # the half model stayed in .partial
    monkeypatch.undo()
    write_colmap(sparse, K, (H, W), T_wc, names, xyz, rgb)  # a rerun replaces the model and clears .partial
    assert pycolmap.Reconstruction(str(sparse)).num_points3D() == 20 and not (tmp_path / "0.partial").exists()
