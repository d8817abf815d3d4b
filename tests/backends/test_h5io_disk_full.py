"""A frame that would not fit on the disk is refused before HDF5 writes it: a write failing on a full disk can crash
the whole process when HDF5 then closes the file (a segfault in h5py's close, seen on a full tmpfs)."""

from __future__ import annotations

import errno
import shutil
from collections import namedtuple

import numpy as np
import pytest

from endo3r.backends import h5io
from endo3r.backends.h5io import ROOM_MARGIN, FramesH5Writer

Usage = namedtuple("Usage", "total used free")


def test_a_frame_without_room_is_refused_before_hdf5_writes_it(tmp_path, monkeypatch):
    frame = np.zeros((1, 64, 80), np.float32)
    room = {"free": ROOM_MARGIN + 3 * frame.nbytes // 2}  # one frame fits, the second does not
    real = shutil.disk_usage
    monkeypatch.setattr(h5io.shutil, "disk_usage", lambda p: Usage(0, 0, room["free"]))
    path = tmp_path / "out.h5"
    with pytest.raises(OSError) as err, FramesH5Writer(path, float_dtype="float32") as out:
        out.append("depth", frame)
        room["free"] -= frame.nbytes
        out.append("depth", frame)
    assert err.value.errno == errno.ENOSPC and "no space left on device for 0.0 MB more" in str(err.value)
    assert not path.exists() and not list(tmp_path.iterdir())  # no final file, no temporary left
    monkeypatch.setattr(h5io.shutil, "disk_usage", real)
    with FramesH5Writer(path, float_dtype="float32") as out:  # room again: written as ever
        out.append("depth", frame)
    assert path.is_file()
