"""Export conventions the other export tests leave open: points.ply stores colours red, green, blue by property
name; voxel fusion drops a point on the 21-bit grid limit instead of wrapping it into another voxel; and a folder
written at a fractional frame period loads its own frame indices back."""

from __future__ import annotations

import numpy as np
from _gt_folder import gt_results

from endo3r.export.ply import read_ply, write_ply
from endo3r.export.scene import load_reconstruction_folder
from endo3r.export.writer import ResultWriter, VoxelFusion


def test_ply_colours_are_stored_red_green_blue(tmp_path):
    """points.ply is read by MeshLab / splatting initialisers by property name: red must hold the R channel. A
    round trip through read_ply alone cannot tell a consistent swap, so the bytes are checked too."""
    xyz = np.zeros((2, 3), np.float32)
    rgb = np.array([[200, 10, 1], [3, 120, 250]], np.uint8)
    path = write_ply(tmp_path / "p.ply", xyz, rgb)
    _, back = read_ply(path)
    np.testing.assert_array_equal(back, rgb)
    body = path.read_bytes().split(b"end_header\n", 1)[1]
    assert body[12:15] == bytes([200, 10, 1])  # x y z float32, then red green blue of point 0


def test_voxel_fusion_drops_a_point_on_the_grid_limit_instead_of_wrapping_it(tmp_path):
    """Voxel coordinates must lie in [-2^20, 2^20) to pack into 21 bits per axis: a point whose x index is exactly
    2^20 would carry into the next axis's bits and land as a bogus voxel elsewhere; it is dropped and counted."""
    fusion = VoxelFusion(1.0)
    xyz = np.array([[float(1 << 20) + 0.5, 0.0, 0.0], [1.5, 2.5, 3.5]])
    fusion.add(xyz, np.full((2, 3), 100, np.uint8), np.ones(2), frame=0)
    out, _, _ = fusion.result()
    assert fusion.dropped_far == 1
    np.testing.assert_allclose(out, [[1.5, 2.5, 3.5]])


def test_a_folder_written_at_a_fractional_frame_period_loads_its_own_frame_indices(tmp_path):
    """trajectory.txt stores index / fps to 6 decimals, the only record of which frame a line is; at fps = 3 frame
    1 is 0.333333, and 0.333333 * 3 = 0.999999 must still read back as frame 1 (rounded, not truncated)."""
    writer = ResultWriter(tmp_path / "rec", ply_stride=2, preview=False, fps=3.0)
    for r in gt_results():
        writer.add(r)
    writer.close()
    folder = load_reconstruction_folder(tmp_path / "rec")
    assert folder.indices.tolist() == [0, 1, 2]
