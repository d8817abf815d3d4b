"""A full disk in the middle of `python -m endo3r.reconstruct` (ENOSPC writing frame k's files): the frames written
before it are kept beside out=, in a folder named unfinished, and the last line says where they are and that the run
is incomplete, exit 1. They used to be removed with the staging folder: finishing the run needs space the disk has
not, but the frames of a live session cannot be recorded again."""

from __future__ import annotations

import errno
import os

import numpy as np
import torch
from test_reconstruct_stop import folder  # noqa: F401 - the frames, a fixture

import endo3r.export.writer as writer_module
import endo3r.reconstruct as reconstruct

ARGS = ["random_init=true", "model=tiny", "policy=spann3r", "flow=null", "preview=false", "fov=false"]
ARGS += ["pnp={backend: opencv, max_points: 200, ransac_iters: 20}"]


def _disk_full_at(monkeypatch, name: str) -> None:
    """The disk fills up at the file `name` (e.g. depth/000003.png): its write raises ENOSPC, as on a full disk."""
    real = writer_module._replace_bytes

    def replace_bytes(path, data, fsync=False):
        if path.as_posix().endswith(name):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data, fsync)

    monkeypatch.setattr(writer_module, "_replace_bytes", replace_bytes)


def test_a_full_disk_at_frame_3_keeps_frames_0_to_2_unfinished_and_exits_1(folder, tmp_path, monkeypatch, capsys):  # noqa: F811
    torch.set_num_threads(1)
    out = tmp_path / "out"
    _disk_full_at(monkeypatch, "depth/000003.png")  # after frame 3's .npy: a half-written frame
    assert reconstruct.cli([f"input={folder}", f"out={out}", *ARGS]) == 1
    (kept,) = [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]
    assert kept.name.startswith(".out.unfinished-") and not out.exists()
    assert sorted(os.listdir(kept / "depth")) == [f"{i:06d}.{e}" for i in range(3) for e in ("npy", "png")]
    assert sorted(os.listdir(kept / "images")) == [f"{i:06d}.png" for i in range(3)]
    assert len((kept / "trajectory.txt").read_text().splitlines()) == 3
    assert np.loadtxt(kept / "K.txt").shape == (3, 3)  # what the depth maps need to become points
    assert not (kept / "meta.json").exists() and not (kept / "points.ply").exists()  # not a finished run
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"endo3r.reconstruct: error: {out}: writing frame 3 failed: no space is left on the device")
    assert last.endswith(
        f"; {out} is as it was, and the 3 frames written before it (0-2) are kept in {kept}, unfinished (depth/, "
        "images/, trajectory.txt and K.txt; no points.ply or meta.json)"
    )


def test_a_full_disk_at_the_first_frame_leaves_nothing_behind(folder, tmp_path, monkeypatch, capsys):  # noqa: F811
    torch.set_num_threads(1)
    out = tmp_path / "out"
    _disk_full_at(monkeypatch, "depth/000000.npy")
    assert reconstruct.cli([f"input={folder}", f"out={out}", *ARGS]) == 1
    assert list(tmp_path.iterdir()) == []
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == (
        f"endo3r.reconstruct: error: {out}: writing frame 0 failed: no space is left on the device "
        "(depth/000000.npy); free space there or choose another out="
    )
