"""A full disk (or a read-only one) while reconstructing or exporting: one line naming the folder, what failed and
what to do, a non-zero exit status, no traceback; the previous complete run or export stays."""

from __future__ import annotations

import errno

import pytest
from _gt_folder import gt_results, write_folder

import endo3r.export.colmap as colmap
import endo3r.export.scene as scene
import endo3r.export.writer as writer_module
from endo3r.export.writer import ResultWriter
from endo3r.options import run_cli


def _full(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.fixture(scope="module")
def clip():
    return gt_results()


def test_a_full_disk_at_a_frame_names_out_and_the_frame(clip, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    write_folder(clip[:2], out)
    before = (out / "trajectory.txt").read_bytes()
    writer = ResultWriter(out, preview=False, fps=25.0)
    writer.add(clip[0])
    monkeypatch.setattr(writer_module, "_replace_bytes", _full)
    with pytest.raises(OSError) as caught:
        writer.add(clip[1])
    writer.abort()
    assert caught.value.errno == errno.ENOSPC
    assert str(caught.value) == (
        f"{out}: writing frame 1 failed: no space is left on the device; free space there or choose another out="
    )
    assert (out / "trajectory.txt").read_bytes() == before  # the previous run is kept

    def reconstruct(argv):
        raise caught.value

    assert run_cli(reconstruct, "endo3r.reconstruct", []) == 1
    err = capsys.readouterr().err
    assert err == f"endo3r.reconstruct: error: {caught.value}\n"


def test_an_os_error_that_is_no_output_problem_still_shows_its_traceback():
    def bug(argv):
        raise OSError(errno.EBADF, "Bad file descriptor")

    with pytest.raises(OSError, match="Bad file descriptor"):
        run_cli(bug, "endo3r.x", [])


def test_an_export_on_a_full_disk_is_one_line_and_keeps_the_previous_model(clip, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    write_folder(clip, out)
    scene.export_scene(out, ["colmap"])
    sparse = out / "colmap" / "sparse" / "0"
    before = {p.name: p.read_bytes() for p in sparse.iterdir()}
    monkeypatch.setattr(colmap, "write_points3D_binary", _full)
    with pytest.raises(SystemExit) as caught:
        scene.main([str(out), "--to", "colmap"])
    assert caught.value.code == 1
    assert capsys.readouterr().err == (
        f"python -m endo3r.export.scene: error: {out}: writing the colmap export failed: no space is left on the "
        "device; free space there\n"
    )
    assert {p.name: p.read_bytes() for p in sparse.iterdir()} == before
    assert not (out / "colmap" / "sparse" / "0.partial").exists()  # the half model, which held the space, is gone


def test_ctrl_c_in_an_export_is_one_line_with_status_130(clip, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    write_folder(clip, out)

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(colmap, "write_points3D_binary", ctrl_c)
    with pytest.raises(SystemExit) as caught:
        scene.main([str(out), "--to", "colmap"])
    assert caught.value.code == 130
    assert (
        capsys.readouterr().err
        == "python -m endo3r.export.scene: interrupted; rerun the same command to export again\n"
    )
