"""HDF5 per-sequence caches: round trip, dtype policy, chunking, atomic write, lazy reader."""

import pickle

import h5py
import numpy as np
import pytest

from endo3r.backends.h5io import FramesH5, write_frames_h5


def test_round_trip_dtypes_and_chunks(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(10, 200, (3, 16, 20)).astype(np.float32)
    flow = rng.normal(0, 5, (2, 16, 20, 2)).astype(np.float32)
    valid = rng.random((2, 16, 20)) > 0.5
    path = write_frames_h5(
        tmp_path / "seq.h5",
        {"depth": depth, "flow_fwd": flow, "valid_fwd": valid},
        quantum={"flow_fwd": 1 / 64},
        attrs={"stage": "x"},
    )
    assert [p.name for p in tmp_path.iterdir()] == ["seq.h5"]  # no temporary left behind
    with h5py.File(path) as f:
        assert f["depth"].dtype == np.float16 and f["depth"].chunks == (1, 16, 20)
        assert f["flow_fwd"].chunks == (1, 16, 20, 2) and f["valid_fwd"].dtype == bool
        assert f["depth"].compression == "gzip"
    r = FramesH5(path)
    assert sorted(r.keys()) == ["depth", "flow_fwd", "valid_fwd"] and r.length("depth") == 3
    d1 = r.read("depth", 1)
    assert d1.dtype == np.float32
    np.testing.assert_allclose(d1, depth[1], rtol=1e-3)
    np.testing.assert_allclose(r.read("flow_fwd"), flow, atol=1 / 128 + 1e-2)
    assert np.all((r.read("flow_fwd") * 64) == np.round(r.read("flow_fwd") * 64))
    np.testing.assert_array_equal(r.read("valid_fwd", slice(0, 2)), valid)
    assert r.attrs["stage"] == "x"
    r2 = pickle.loads(pickle.dumps(r))
    np.testing.assert_array_equal(r2.read("depth", 0), r.read("depth", 0))
    with pytest.raises(KeyError, match="depth_gt"):
        r.read("depth_gt", 0)
    r.close()


def test_overflow_and_failed_write_leave_nothing(tmp_path):
    with pytest.raises(ValueError, match="'depth'.*float16"):
        write_frames_h5(tmp_path / "a.h5", {"depth": np.full((1, 2, 2), 1e6, np.float32)})
    assert list(tmp_path.iterdir()) == []
    path = write_frames_h5(tmp_path / "a.h5", {"depth": np.full((1, 2, 2), 1e6)}, dtypes={"depth": "float32"})
    assert FramesH5(path).read("depth", 0)[0, 0] == 1e6
    # Non-finite values do not count towards the float16 range check and survive the round trip.
    arr = np.array([[[np.nan, np.inf], [1.5, -2.0]]], np.float32)
    back = FramesH5(write_frames_h5(tmp_path / "b.h5", {"x": arr})).read("x", 0)
    assert np.isnan(back[0, 0]) and back[0, 1] == np.inf and back[1, 0] == 1.5
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        FramesH5(tmp_path / "missing.h5")


def test_frame_by_frame_writer_matches_whole_write_and_is_atomic(tmp_path):
    from endo3r.backends.h5io import FramesH5Writer

    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 200, (5, 6, 7)).astype(np.float32)
    left = rng.integers(0, 255, (5, 6, 7, 3), dtype=np.uint8)
    write_frames_h5(tmp_path / "whole.h5", {"depth": depth, "left": left}, attrs={"kind": "stereo"})
    with FramesH5Writer(tmp_path / "stream.h5") as w:
        for t in range(5):
            w.append("depth", depth[t : t + 1])
            w.append("left", left[t : t + 1])
        w.attrs["kind"] = "stereo"
    a, b = FramesH5(tmp_path / "whole.h5"), FramesH5(tmp_path / "stream.h5")
    for name in ("depth", "left"):
        np.testing.assert_array_equal(a.read(name), b.read(name))
    assert b.attrs["kind"] == "stereo" and b.length("left") == 5
    with pytest.raises(ValueError, match="frames are"):
        with FramesH5Writer(tmp_path / "bad.h5") as w:
            w.append("left", left[:1])
            w.append("left", left[:1, :3])  # a frame of another size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stream.h5", "whole.h5"]  # no final name, no temp file
