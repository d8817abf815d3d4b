"""A full disk at frame k (`ResultWriter.add` raising ENOSPC): `keep_written` keeps frames 0..k-1 whole beside out=
(`.<name>.unfinished-<tag>`), without frame k's half-written files or a cut trajectory line, and out= keeps the
previous run; `save_results` does so for its loop. They used to be removed with the staging folder."""

from __future__ import annotations

import errno
import os

import cv2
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


def _video_frames(path) -> int:
    capture = cv2.VideoCapture(str(path))
    n = 0
    while capture.read()[0]:
        n += 1
    capture.release()
    return n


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
        "unfinished (depth/, images/, trajectory.txt, preview.mp4; no points.ply or meta.json)"
    )
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    # nothing hidden: the preview of frames 0-1 (save_results writes one) is finished and kept under its own name
    assert sorted(os.listdir(kept)) == ["depth", "images", "preview.mp4", "trajectory.txt"]
    assert _video_frames(kept / "preview.mp4") == 2
    assert not [n for n in os.listdir(kept / "depth") + os.listdir(kept) if n.endswith(".tmp")]
    assert sorted(os.listdir(kept / "depth")) == [f"{i:06d}.{e}" for i in range(2) for e in ("npy", "png")]
    assert len((kept / "trajectory.txt").read_text().splitlines()) == 2


class _StandIn:
    """`real` (a file, a video writer) with the methods a subclass gives replaced: the disk that fills up."""

    def __init__(self, real):
        self.real = real

    def __getattr__(self, name):
        return getattr(self.real, name)


class _FullAtTrajectory(_StandIn):
    """trajectory.txt on a disk that fills up halfway through a line."""

    def write(self, line):
        self.real.write(line[:7])
        self.real.flush()
        raise OSError(errno.ENOSPC, "No space left on device")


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


class _CutShortVideo(_StandIn):
    """A preview video writer on a disk that fills up: its release leaves the mp4 without its end (its index)."""

    def __init__(self, real, path):
        super().__init__(real)
        self.path = path

    def release(self):
        self.real.release()
        os.truncate(self.path, os.path.getsize(self.path) // 2)


def test_a_preview_the_full_disk_cut_short_is_removed_not_left_hidden(clip, tmp_path):
    out = tmp_path / "out"
    writer = ResultWriter(out, preview=True, fps=25.0)
    writer.add(clip[0])
    writer.add(clip[1])
    writer._video = _CutShortVideo(writer._video, writer.folder / ".preview-partial.mp4")
    full = writer_module.output_error(OSError(errno.ENOSPC, "No space left on device"), out, "writing frame 2")
    err = writer.keep_written(full)
    kept = _kept(out)
    assert sorted(os.listdir(kept)) == ["K.txt", "depth", "images", "trajectory.txt"]
    assert "(depth/, images/, trajectory.txt and K.txt; no points.ply" in str(err)


def test_a_real_write_error_naming_no_file_still_names_the_frame_and_its_file(clip, tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    out = tmp_path / "out"
    writer = ResultWriter(out, preview=True, fps=25.0)
    writer.add(clip[0])
    writer.add(clip[1])
    os.symlink("/dev/full", writer.folder / "depth" / "000002.npy.tmp")  # write(2) there: ENOSPC, filename None
    with pytest.raises(OSError) as caught:
        writer.add(clip[2])
    root = caught.value
    while root.__cause__ is not None:
        root = root.__cause__
    assert caught.value.errno == errno.ENOSPC and root.filename is None  # what the OS said: no file named
    err = writer.keep_written(caught.value)
    kept = _kept(out)
    assert str(err).startswith(
        f"{out}: writing frame 2 failed: no space is left on the device (depth/000002.npy.tmp); "
    )
    assert "the 2 frames written before it (0-1) are kept" in str(err) and "preview.mp4 and K.txt;" in str(err)
    assert sorted(os.listdir(kept / "depth")) == [f"{i:06d}.{e}" for i in range(2) for e in ("npy", "png")]
    assert _video_frames(kept / "preview.mp4") == 2


def test_give_up_keeps_the_frames_only_for_a_failed_write_of_out(clip, tmp_path):
    """The one policy of save_results and reconstruct at a frame: a full disk keeps the frames (its restated error
    caused by the OS's), any other error removes the staging folder and comes back as it was."""
    full, other = tmp_path / "full", tmp_path / "other"
    writers = {}
    for out in (full, other):
        writers[out] = ResultWriter(out, preview=False, fps=25.0)
        writers[out].add(clip[0])
    os.symlink("/dev/full", writers[full].folder / "depth" / "000001.npy.tmp")  # frame 1's write: ENOSPC
    with pytest.raises(OSError) as caught:
        writers[full].add(clip[1])
    cause = caught.value
    restated = writers[full].give_up(cause)
    assert restated is not cause and restated.__cause__ is cause and restated.errno == errno.ENOSPC
    assert (_kept(full) / "depth" / "000000.npy").is_file() and not (_kept(full) / "depth" / "000001.npy").exists()
    assert str(restated).startswith(f"{full}: ") and str(_kept(full)) in str(restated)
    stop = KeyboardInterrupt()
    assert writers[other].give_up(stop) is stop and stop.__cause__ is None
    assert sorted(p.name for p in tmp_path.iterdir()) == [_kept(full).name]  # other's staging folder is gone
