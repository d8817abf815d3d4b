"""A full disk at frame k (`ResultWriter.add` raising ENOSPC): `keep_written` keeps frames 0..k-1 whole beside out=
(`.<name>.unfinished-<tag>`), without frame k's half-written files or a cut trajectory line, and out= keeps the
previous run; `save_results` does so for its loop. They used to be removed with the staging folder."""

from __future__ import annotations

import errno
import os

import pytest
from _gt_folder import gt_results, write_folder

import endo3r.export.writer as writer_module
from endo3r.export.staging import is_output_error
from endo3r.export.writer import ResultWriter, save_results


@pytest.fixture(scope="module")
def clip():
    return gt_results()


def _kept(out):
    (kept,) = [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    assert kept.name.startswith(f".{out.name}.unfinished-")
    return kept


def test_a_disk_full_from_frame_2_keeps_frames_0_and_1_and_the_previous_run(clip, tmp_path, monkeypatch):
    out = tmp_path / "out"
    write_folder(clip[:1], out)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    real = writer_module._replace_bytes

    def full_from_frame_2(path, data, fsync=False):
        if path.name.startswith("000002") or path.name == "K.txt":  # nothing fits any more
            raise OSError(errno.ENOSPC, "No space left on device", str(path) + ".tmp")
        real(path, data, fsync)

    monkeypatch.setattr(writer_module, "_replace_bytes", full_from_frame_2)
    with pytest.raises(OSError) as caught:
        save_results(clip, out, fps=25.0)
    kept = _kept(out)
    assert caught.value.errno == errno.ENOSPC and is_output_error(caught.value)  # exit 1, one line
    assert str(caught.value) == (
        f"{out}: writing frame 2 failed: no space is left on the device (depth/000002.npy.tmp); free space there or "
        f"choose another out=; {out} is as it was, and the 2 frames written before it (0-1) are kept in {kept}, "
        "unfinished (depth/, images/, trajectory.txt; no points.ply or meta.json)"
    )
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert sorted(n for n in os.listdir(kept) if not n.startswith(".")) == ["depth", "images", "trajectory.txt"]
    assert not [n for n in os.listdir(kept / "depth") + os.listdir(kept) if n.endswith(".tmp")]
    assert sorted(os.listdir(kept / "depth")) == [f"{i:06d}.{e}" for i in range(2) for e in ("npy", "png")]
    assert len((kept / "trajectory.txt").read_text().splitlines()) == 2


class _FullAtTrajectory:
    """trajectory.txt on a disk that fills up halfway through a line."""

    def __init__(self, real):
        self.real = real

    def write(self, line):
        self.real.write(line[:7])
        self.real.flush()
        raise OSError(errno.ENOSPC, "No space left on device")

    def __getattr__(self, name):
        return getattr(self.real, name)


def test_a_trajectory_line_cut_short_goes_with_its_frame(clip, tmp_path):
    out = tmp_path / "out"
    writer = ResultWriter(out, preview=False, fps=25.0)
    writer.add(clip[0])
    whole = (writer.folder / "trajectory.txt").read_text()
    writer._traj = _FullAtTrajectory(writer._traj)
    with pytest.raises(OSError) as caught:
        writer.add(clip[1])
    err = writer.keep_written(caught.value)
    kept = _kept(out)
    assert writer.kept == kept and f"the frame written before it (0) is kept in {kept}" in str(err)
    assert (kept / "trajectory.txt").read_text() == whole  # frame 1's 7 characters are gone
    assert sorted(os.listdir(kept / "depth")) == ["000000.npy", "000000.png"]  # and its depth files
    assert (kept / "K.txt").is_file()


def test_with_no_frame_written_there_is_nothing_to_keep(tmp_path):
    out = tmp_path / "out"
    writer = ResultWriter(out, preview=False, fps=25.0)
    full = OSError(errno.ENOSPC, "No space left on device")
    assert writer.keep_written(full) is full
    assert list(tmp_path.iterdir()) == [] and writer.kept is None
