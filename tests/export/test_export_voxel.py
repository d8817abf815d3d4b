"""Voxel-fused point cloud of `ResultWriter(voxel=...)`: checked against planes with known noise, hand-computed
weighted means, an independent per-voxel reference, and (voxel=None) the writer as it was before fusion existed."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from endo3r.export.ply import read_ply, write_ply
from endo3r.export.writer import _HALF, ResultWriter, VoxelFusion, _pack, neighbor_counts
from endo3r.reconstruct import FrameResult

REPO = Path(__file__).resolve().parents[2]


def _frame(index: int, pts: np.ndarray, conf: np.ndarray, rgb: np.ndarray) -> FrameResult:
    """A FrameResult holding given world points (H, W, 3), confidences (H, W) and colours (H, W, 3)."""
    h, w = conf.shape
    K = np.array([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]])
    return FrameResult(
        index=index,
        pts3d_world=pts.astype(np.float32),
        conf=conf.astype(np.float32),
        depth=np.abs(pts[..., 2]).astype(np.float32) + 1.0,
        K=K,
        T_wc=np.eye(4),
        image=rgb,
    )


def _reference(xyz: np.ndarray, rgb: np.ndarray, w: np.ndarray, voxel: float):
    """Per-voxel weighted means the plain way (row-wise np.unique): xyz, rgb (float), sum w, sum w^2, point count."""
    _, inv, count = np.unique(np.floor(xyz / voxel).astype(np.int64), axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    sw = np.bincount(inv, w)
    mean = np.stack([np.bincount(inv, w * xyz[:, i]) for i in range(3)], 1) / sw[:, None]
    col = np.stack([np.bincount(inv, w * rgb[:, i]) for i in range(3)], 1) / sw[:, None]
    return mean, col, sw, np.bincount(inv, w * w), count


def _match(fused: np.ndarray, ref: np.ndarray, voxel: float) -> np.ndarray:
    """Index into `ref` of each fused point (the voxel it lies in: a mean of points in a voxel stays in it)."""
    keyf = {tuple(c): i for i, c in enumerate(np.floor(ref / voxel).astype(np.int64))}
    return np.array([keyf[tuple(c)] for c in np.floor(fused.astype(np.float64) / voxel).astype(np.int64)])


def test_noisy_plane_fuses_to_one_point_per_voxel_with_averaged_noise():
    """A plane z = 50.5 seen by N frames with noise sigma: one point per 1 mm voxel of its 60 x 60 mm area, each
    off the plane by a weighted mean of the noise (variance sigma^2 sum w^2 / (sum w)^2, as a chi-square test)."""
    rng = np.random.default_rng(0)
    voxel, sigma, n_frames, per_frame, side = 1.0, 0.08, 8, 40_000, 60.0
    fusion = VoxelFusion(voxel, min_merge=1)  # merge every frame, so later frames take the in-place path
    all_xyz, all_w = [], []
    for i in range(n_frames):
        xyz = np.c_[rng.uniform(0, side, (per_frame, 2)), np.full(per_frame, 50.5)] + rng.normal(
            0, sigma, (per_frame, 3)
        )
        w = rng.uniform(1.5, 10.0, per_frame)
        fusion.add(xyz, np.zeros((per_frame, 3), np.uint8), w, frame=i)
        all_xyz.append(xyz), all_w.append(w)
    fused, _, dropped = fusion.result()
    assert dropped == 0
    # the plane lies mid-layer, 6 sigma from the layer's faces: every point stays in z-layer 50
    assert np.all(np.floor(fused[:, 2] / voxel) == 50)
    inside = np.all((fused[:, :2] >= 0) & (fused[:, :2] < side), axis=1)
    assert inside.sum() == side * side / voxel**2  # every voxel of the area, once
    assert len(fused) - inside.sum() <= 4 * side / voxel + 4  # noise leaks points one voxel past the edges only
    xyz, w = np.concatenate(all_xyz), np.concatenate(all_w)
    mean, _, sw, sw2, count = _reference(xyz, np.zeros_like(xyz), w, voxel)
    idx = _match(fused, mean, voxel)
    np.testing.assert_allclose(fused, mean[idx], atol=2e-5)  # float32 output
    # z-noise is independent of the voxel a point falls in (x, y decide that): exact Gaussian mean of the noise
    var = sigma**2 * sw2[idx] / sw[idx] ** 2
    chi2 = (fused[:, 2].astype(np.float64) - 50.5) ** 2 / var
    assert 0.9 < chi2.mean() < 1.1  # 3600+ voxels: the mean of chi-square(1) has sd ~0.024
    well_seen = count[idx] >= n_frames * per_frame * voxel**2 / side**2 / 2
    assert well_seen.sum() >= side * side * 0.95
    assert np.abs(fused[well_seen, 2] - 50.5).max() < 4.5 * sigma / np.sqrt(n_frames)  # the spec's noise / sqrt(N)


def test_tilted_plane_occupies_its_analytic_voxel_count_and_colours_follow_the_weighted_mean():
    """A tilted plane crosses Area * |n|_1 / voxel^2 voxels; colours linear in position stay linear in the fused
    position (both are the same weighted mean), and merging frames in place or late gives the same cloud."""
    rng = np.random.default_rng(1)
    voxel, side, n_frames, per_frame = 1.0, 60.0, 6, 30_000
    n = np.array([1.0, 2.0, 5.0]) / np.linalg.norm([1.0, 2.0, 5.0])
    e1 = np.cross(n, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    origin = np.array([3.3, -7.1, 50.2])
    grad = np.stack([2.5 * e1, 2.5 * e2, 30.0 * n])  # rgb = 40 + grad @ (p - origin), within 0..255
    early, late = VoxelFusion(voxel, min_merge=1), VoxelFusion(voxel, min_merge=10**9)
    all_xyz, all_rgb, all_w = [], [], []
    for i in range(n_frames):
        ab = rng.uniform(0, side, (per_frame, 2))
        xyz = origin + ab[:, :1] * e1 + ab[:, 1:] * e2 + rng.normal(0, 0.02, (per_frame, 3))
        rgb = np.rint(40 + (xyz - origin) @ grad.T).astype(np.uint8)
        w = rng.uniform(1.5, 30.0, per_frame)
        early.add(xyz, rgb, w, frame=i), late.add(xyz, rgb, w, frame=i)
        all_xyz.append(xyz), all_rgb.append(rgb), all_w.append(w)
    fused, col, _ = early.result()
    analytic = side * side * np.abs(n).sum() / voxel**2
    # voxels the plane only grazes are often missed at 50 points / mm^2 (~7%); the border adds a few per mm
    assert 0.9 * analytic < len(fused) < 1.1 * analytic
    assert np.abs((fused - origin) @ n).max() < 0.1  # a plane's centroid lies on the plane: only noise is left
    lin = 40 + (fused.astype(np.float64) - origin) @ grad.T
    assert np.abs(col - lin).max() <= 1.0 + 1e-3  # input rounding (<= 0.5 on average) + output rounding (0.5)
    mean, ref_col, *_ = _reference(np.concatenate(all_xyz), np.concatenate(all_rgb), np.concatenate(all_w), voxel)
    idx = _match(fused, mean, voxel)
    assert len(fused) == len(mean) and len(set(idx)) == len(idx)
    np.testing.assert_allclose(fused, mean[idx], atol=2e-5)
    assert np.abs(col.astype(float) - ref_col[idx]).max() <= 0.5 + 1e-6
    fused2, col2, _ = late.result()
    np.testing.assert_allclose(fused2, fused, atol=2e-5)
    assert np.abs(col2.astype(int) - col.astype(int)).max() <= 1


def _write(out: Path, frames, **kw) -> dict:
    writer = ResultWriter(out, preview=False, images=False, ply_stride=1, conf_thresh=1.5, **kw)
    for r in frames:
        writer.add(r)
    return writer.close()


def test_a_confident_point_pulls_its_voxel_and_min_views_drops_one_frame_voxels(tmp_path):
    # frame 0: nine points of confidence 2 at (0.2, 0.2, 0.2), black; frame 1: one of confidence 100 at
    # (0.8, 0.8, 0.8), coloured, plus a one-frame outlier far away and a pixel under the threshold
    pts0, conf0 = np.full((3, 3, 3), 0.2), np.full((3, 3), 2.0)
    pts1 = np.array([[[0.8, 0.8, 0.8], [40.3, 40.3, 40.3], [0.5, 0.5, 0.5]]])
    conf1 = np.array([[100.0, 5.0, 1.0]])  # the last is below conf_thresh=1.5: not fused
    rgb1 = np.array([[[200, 100, 50], [9, 9, 9], [255, 255, 255]]], np.uint8)
    frames = [_frame(0, pts0, conf0, np.zeros((3, 3, 3), np.uint8)), _frame(1, pts1, conf1, rgb1)]
    meta = _write(tmp_path / "a", frames, voxel=1.0)
    xyz, rgb = read_ply(tmp_path / "a" / "points.ply")
    assert meta["ply_points"] == len(xyz) == 2 and meta["ply_voxel"] == 1.0 and meta["ply_voxel_coarsened"] == []
    near = np.argmin(np.linalg.norm(xyz, axis=1))
    w_mean = (9 * 2.0 * 0.2 + 100.0 * 0.8) / (9 * 2.0 + 100.0)  # 0.7085: the unweighted mean would be 0.26
    np.testing.assert_allclose(xyz[near], [w_mean] * 3, rtol=1e-6)
    np.testing.assert_array_equal(rgb[near], np.rint(np.array([200, 100, 50]) * 100.0 / 118.0))
    np.testing.assert_allclose(xyz[1 - near], [40.3] * 3, rtol=1e-6)
    meta = _write(tmp_path / "b", frames, voxel=1.0, min_views=2)
    xyz, _ = read_ply(tmp_path / "b" / "points.ply")
    assert meta["ply_voxels_below_min_views"] == 1 and meta["ply_min_views"] == 2
    np.testing.assert_allclose(xyz, [[w_mean] * 3], rtol=1e-6)
    with pytest.raises(ValueError, match="min_views=2 filters voxels: it needs voxel=<size>"):
        ResultWriter(tmp_path / "c", min_views=2)


def _strip_frames(n_frames: int, h: int = 40, w: int = 60, seed: int = 3) -> list[FrameResult]:
    """A camera sliding along a wavy surface: each frame sees a 30 x 20 mm strip, 4 mm further than the last."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n_frames):
        x, y = np.meshgrid(np.linspace(0, 30, w) + 4.0 * i, np.linspace(0, 20, h))
        z = 50 + 3 * np.sin(x / 7) * np.cos(y / 5)
        pts = np.stack([x, y, z], -1) + rng.normal(0, 0.05, (h, w, 3))
        rgb = np.clip(np.rint(np.stack([x * 3, y * 5, z], -1)), 0, 255).astype(np.uint8)
        frames.append(_frame(i, pts, rng.uniform(1.6, 8.0, (h, w)), rgb))
    return frames


def test_grid_coarsens_instead_of_exceeding_max_points(tmp_path):
    frames = _strip_frames(12)
    writer = ResultWriter(tmp_path / "small", preview=False, images=False, ply_stride=1, voxel=0.25, max_points=3000)
    held = []
    for r in frames:
        writer.add(r)
        held.append(writer.fusion.occupied)
    meta = writer.close()
    assert max(held) <= 3000
    events = meta["ply_voxel_coarsened"]
    assert events and events[0]["frame"] > 0  # coarsened mid-stream, not on the first frame
    assert meta["ply_voxel_requested"] == 0.25 and meta["ply_voxel"] == 0.25 * 2 ** len(events)
    assert all(e["voxels_before"] > 3000 for e in events) and events[-1]["voxels_after"] <= 3000
    xyz, rgb = read_ply(tmp_path / "small" / "points.ply")
    assert len(xyz) == meta["ply_points"] <= 3000
    # coarsening merges exact sums: the cloud is the one a grid started at the final size gives
    meta_ref = _write(tmp_path / "ref", frames, voxel=meta["ply_voxel"])
    xyz_ref, rgb_ref = read_ply(tmp_path / "ref" / "points.ply")
    assert meta_ref["ply_voxel_coarsened"] == [] and len(xyz_ref) == len(xyz)
    np.testing.assert_allclose(xyz, xyz_ref, atol=1e-4)
    assert np.abs(rgb.astype(int) - rgb_ref.astype(int)).max() <= 1


def test_voxel_grid_drops_points_beyond_its_range_and_rejects_bad_sizes(caplog):
    fusion = VoxelFusion(1e-3)
    xyz = np.array([[5000.0, 0, 0], [0.01, 0.02, 0.03]])  # a wild prediction 5 m away, beyond 2^20 voxels of 1 um
    fusion.add(xyz, np.zeros((2, 3), np.uint8), np.ones(2), frame=7)
    assert fusion.dropped_far == 1 and fusion.occupied == 1 and "frame 7" in caplog.text
    kept, _, _ = fusion.result()
    np.testing.assert_allclose(kept, xyz[1:], atol=1e-6)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="expected a positive voxel size"):
            VoxelFusion(bad)


def test_without_voxel_every_confident_point_is_kept_below_the_cap(tmp_path):
    frames = _strip_frames(5, h=30, w=40)
    writer = ResultWriter(tmp_path / "run", ply_stride=2, max_points=100_000, preview=False, fps=10.0)
    for r in frames:
        writer.add(r)
    meta = writer.close()
    keep = [r.conf[::2, ::2] > 1.5 for r in frames]
    xyz = np.concatenate([r.pts3d_world[::2, ::2][k] for r, k in zip(frames, keep, strict=True)])
    rgb = np.concatenate([r.image[::2, ::2][k] for r, k in zip(frames, keep, strict=True)])
    write_ply(tmp_path / "expected.ply", xyz, rgb)
    assert (tmp_path / "expected.ply").read_bytes() == (tmp_path / "run" / "points.ply").read_bytes()
    assert "ply_voxel" not in meta and meta["ply_points"] == len(xyz)


def test_without_voxel_the_cap_keeps_a_uniform_sample_of_exactly_max_points(tmp_path):
    # each frame's points sit at its own z, so the written cloud tells how many of each frame survived
    h, w, n_frames, cap = 40, 50, 12, 3000
    writer = ResultWriter(tmp_path, ply_stride=1, max_points=cap, preview=False, images=False)
    base = _strip_frames(1, h=h, w=w)[0]
    held = []
    for i in range(n_frames):
        pts = base.pts3d_world.copy()
        pts[..., 2] = 100.0 + i
        writer.add(dataclasses.replace(base, index=i, pts3d_world=pts, conf=np.full((h, w), 3.0, np.float32)))
        held.append(writer._n_pts)
    meta = writer.close()
    xyz, _ = read_ply(tmp_path / "points.ply")
    assert len(xyz) == cap == meta["ply_points"]
    counts = np.bincount(np.rint(xyz[:, 2] - 100.0).astype(int), minlength=n_frames)
    expected = cap / n_frames  # every frame offered the same number of points
    sd = np.sqrt(expected * (1 - 1 / n_frames))
    assert np.abs(counts - expected).max() < 5 * sd, counts  # early and late frames alike
    # the held cloud never grows past twice the cap, however long the stream (and was thinned more than once)
    assert max(held) <= 2 * cap and sum(b < a for a, b in zip(held, held[1:])) >= 2


def test_reconstruct_cli_takes_ply_voxel():
    from endo3r.options import parse_options
    from endo3r.reconstruct import ReconstructConfig

    assert parse_options(ReconstructConfig, ["input=x.mp4"], "t").ply_voxel is None
    assert parse_options(ReconstructConfig, ["input=x.mp4", "ply_voxel=0.5"], "t").ply_voxel == 0.5
    opts = parse_options(ReconstructConfig, ["input=x.mp4", "ply_voxel=0.5", "ply_min_neighbors=4"], "t")
    assert opts.ply_min_neighbors == 4


@pytest.mark.parametrize("min_merge", [1, 10**9])  # frames merged in place / all pending until the end
def test_min_views_counts_frames_not_points(min_merge):
    a, b, c = [0.5, 0.5, 0.5], [5.5, 0.5, 0.5], [0.5, 5.5, 0.5]
    seen = [[a, a, c], [a, b, b, b], [a, c]]  # A in 3 frames, B in 1 (three points), C in 2
    for min_views, expect in ((1, [a, c, b]), (2, [a, c]), (3, [a]), (4, [])):
        fusion = VoxelFusion(1.0, min_views=min_views, min_merge=min_merge)
        for i, pts in enumerate(seen):
            fusion.add(np.array(pts), np.zeros((len(pts), 3), np.uint8), np.ones(len(pts)), frame=i)
        xyz, _, dropped = fusion.result()
        np.testing.assert_allclose(xyz, np.array(expect).reshape(-1, 3))  # key order: x index, then y
        assert dropped == 3 - len(expect)


def test_sparse_voxels_coarsen_over_several_doublings_until_they_fit():
    # 64 points 8 voxels apart: one doubling merges none of them, four doublings (voxel 16) leave a 4x4 grid
    i, j = np.mgrid[0:8, 0:8]
    xyz = np.stack([8.0 * i.ravel() + 0.5, 8.0 * j.ravel() + 0.5, np.full(64, 0.5)], axis=1)
    fusion = VoxelFusion(1.0, max_voxels=16, min_merge=1)
    fusion.add(xyz, np.zeros((64, 3), np.uint8), np.ones(64), frame=0)
    assert fusion.voxel == 16.0 and [e["voxel"] for e in fusion.coarsened] == [2.0, 4.0, 8.0, 16.0]
    got, _, _ = fusion.result()
    ref = VoxelFusion(16.0)
    ref.add(xyz, np.zeros((64, 3), np.uint8), np.ones(64))
    want, _, _ = ref.result()
    assert len(got) == 16
    np.testing.assert_allclose(got, want, atol=1e-5)  # the 2x2 means, as a grid started at 16 holds them
    with pytest.raises(ValueError, match="cannot fit 2 voxels into max_voxels=1"):
        VoxelFusion(1.0, max_voxels=1).add(
            np.array([[0.5, 0.5, 0.5], [-0.5, 0.5, 0.5]]), np.zeros((2, 3), np.uint8), np.ones(2)
        )


def _brute_neighbors(coords: np.ndarray) -> np.ndarray:
    """Occupied neighbours of each voxel among `coords` (M, 3), by set look-ups over the 26 offsets."""
    occupied = {tuple(c) for c in coords.tolist()}
    offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)]
    return np.array([sum((x + a, y + b, z + c) in occupied for a, b, c in offsets) for x, y, z in coords.tolist()])


def test_neighbor_counts_match_a_set_count_and_a_flat_plate_analytically():
    rng = np.random.default_rng(5)
    coords = np.unique(rng.integers(-3, 4, (150, 3)), axis=0)  # ~150 of 343 voxels: every count 0..26 is likely
    # voxels at the grid's range edges, where adding a packed offset would carry into the next field: a voxel at
    # z = _HALF - 1 must not see (x, y + 1, -_HALF + 1), nor x = _HALF - 1 wrap into the sign bit
    edge = np.array([[0, 0, _HALF - 1], [0, 1, -_HALF + 1], [_HALF - 1, 5, 5], [-_HALF + 1, 5, 5], [0, -_HALF + 1, 9]])
    coords = np.concatenate([coords, edge])
    keys = _pack(coords)
    order = np.argsort(keys)
    np.testing.assert_array_equal(neighbor_counts(keys[order]), _brute_neighbors(coords[order]))
    assert neighbor_counts(_pack(edge[np.argsort(_pack(edge))])).tolist() == [0] * len(edge)
    # a one-voxel-thick 10 x 10 plate: 8 neighbours inside, 5 on an edge, 3 at a corner
    i, j = np.mgrid[0:10, 0:10]
    plate = np.stack([i.ravel(), j.ravel(), np.zeros(100, np.int64)], 1)
    counts = neighbor_counts(_pack(plate)).reshape(10, 10)  # _pack keeps the rows' order (already sorted)
    border = (i == 0) | (i == 9) | (j == 0) | (j == 9)
    corner = (i % 9 == 0) & (j % 9 == 0)
    assert (counts[~border] == 8).all() and (counts[border & ~corner] == 5).all() and (counts[corner] == 3).all()


def _surface_with_outliers(n_frames: int = 4, per_frame: int = 20_000, n_out: int = 400, seed: int = 6):
    """Frames (1, N) of a wavy 60 x 40 mm surface (1 mm voxels) plus scattered outliers at least 4 mm off it.

    Returns:
        The frames, and the voxel coordinates (sets of tuples) that hold surface points and only outliers.
    """
    rng = np.random.default_rng(seed)

    def height(x, y):
        return 50.0 + 3.0 * np.sin(x / 7.0) * np.cos(y / 5.0)

    frames, surf, outl = [], set(), set()
    for i in range(n_frames):
        x, y = rng.uniform(0, 60, per_frame), rng.uniform(0, 40, per_frame)
        s = np.stack([x, y, height(x, y)], 1) + rng.normal(0, 0.05, (per_frame, 3))
        o = np.stack([rng.uniform(0, 60, 4 * n_out), rng.uniform(0, 40, 4 * n_out), rng.uniform(30, 70, 4 * n_out)], 1)
        o = o[np.abs(o[:, 2] - height(o[:, 0], o[:, 1])) > 4.0][: n_out // n_frames]
        pts = np.concatenate([s, o])
        surf |= {tuple(c) for c in np.floor(s).astype(np.int64).tolist()}
        outl |= {tuple(c) for c in np.floor(o).astype(np.int64).tolist()}
        rgb = rng.integers(0, 256, (len(pts), 3)).astype(np.uint8)
        frames.append(_frame(i, pts[None], rng.uniform(1.6, 8.0, (1, len(pts))), rgb[None]))
    return frames, surf, outl - surf


def test_radius_filter_drops_scattered_outliers_and_keeps_the_surface(tmp_path):
    frames, surf, outl = _surface_with_outliers()
    assert len(outl) > 350 and len(surf) > 3000
    meta_all = _write(tmp_path / "all", frames, voxel=1.0)
    meta = _write(tmp_path / "clean", frames, voxel=1.0, min_neighbors=3)
    xyz, _ = read_ply(tmp_path / "clean" / "points.ply")
    kept = {tuple(c) for c in np.floor(xyz.astype(np.float64)).astype(np.int64).tolist()}  # a mean stays in its voxel
    assert len(kept) == len(xyz) == meta["ply_points"]
    assert len(kept & surf) >= 0.995 * len(surf)  # surface voxels have >= 3 neighbours, even at the border
    assert len(kept & outl) <= 0.02 * len(outl)  # ~0.4% of the volume is occupied: 3 neighbours by chance are rare
    assert meta_all["ply_points"] == len(surf | outl) and meta_all["ply_voxels_isolated"] == 0
    assert meta["ply_min_neighbors"] == 3 and meta["ply_voxels_isolated"] == meta_all["ply_points"] - len(xyz)
    assert meta["ply_voxels_below_min_views"] == 0


def test_radius_filter_is_off_by_default_and_composes_with_min_views(tmp_path):
    frames, _, _ = _surface_with_outliers(n_frames=2, per_frame=3000, n_out=100, seed=7)
    plain, off, both = VoxelFusion(1.0), VoxelFusion(1.0, min_neighbors=0), VoxelFusion(1.0, 10**6, 2, min_neighbors=2)
    views = VoxelFusion(1.0, min_views=2)
    for r in frames:
        for f in (plain, off, both, views):
            f.add(r.pts3d_world[0], r.image[0], r.conf[0], frame=r.index)
    xyz0, rgb0, d0 = plain.result()
    xyz1, rgb1, d1 = off.result()
    np.testing.assert_array_equal(xyz0, xyz1), np.testing.assert_array_equal(rgb0, rgb1)
    assert d0 == d1 == 0 and off.dropped_isolated == 0
    # neighbours are counted among the voxels seen in >= 2 frames, and the two drops are reported apart
    xyz_v, _, dv = views.result()
    xyz_b, _, db = both.result()
    survivors = np.floor(xyz_v.astype(np.float64)).astype(np.int64)
    expect = xyz_v[_brute_neighbors(survivors) >= 2]
    np.testing.assert_array_equal(xyz_b, expect)
    assert db == dv > 0 and both.dropped_isolated == len(xyz_v) - len(expect) > 0
    assert both.result()[0].shape == xyz_b.shape  # result() can be asked again: the filter changes no state
    for bad in (-1, 27):
        with pytest.raises(ValueError, match="min_neighbors=-?[0-9]+: expected 0..26"):
            VoxelFusion(1.0, min_neighbors=bad)
    with pytest.raises(ValueError, match="min_neighbors=3 filters voxels: it needs voxel=<size>"):
        ResultWriter(tmp_path, min_neighbors=3)
