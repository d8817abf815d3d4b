"""One exit status for one kind of error, whichever entry point ends it: a failed write of an output
(`endo3r.export.staging.output_error`: a full disk, a read-only file system, a folder that lost its write permission)
is 1, a path the user named that cannot be used (no access to an input, out= is a file) is 2. An EACCES output error
keeps its class, PermissionError, which used to give 2 through `run_guarded` and 1 through the export's own main."""

from __future__ import annotations

import errno

import pytest

import endo3r.export.scene as scene
from endo3r.export.staging import output_error
from endo3r.options import run_cli

OUTPUT_CASES = {
    "eacces": (errno.EACCES, PermissionError, "permission denied", "make it writable"),
    "erofs": (errno.EROFS, OSError, "the file system is read-only", "remount it writable"),
    "enospc": (errno.ENOSPC, OSError, "no space is left on the device", "free space there"),
}


def _written_error(code: int) -> OSError:
    return output_error(OSError(code, "os text", "out/depth/000001.npy"), "out", "writing frame 1", other=None)


@pytest.mark.parametrize("case", sorted(OUTPUT_CASES))
def test_a_failed_write_of_an_output_is_1_for_a_command_and_for_the_export(case, monkeypatch, capsys):
    code, cls, reason, todo = OUTPUT_CASES[case]
    err = _written_error(code)
    assert type(err) is cls and err.errno == code  # the class and errno stay the OS's

    def command(argv):
        raise err

    assert run_cli(command, "endo3r.fake", []) == 1
    line = f"out: writing frame 1 failed: {reason} (out/depth/000001.npy); {todo}"
    assert capsys.readouterr().err == f"endo3r.fake: error: {line}\n"

    def export(*args, **kwargs):
        raise err

    monkeypatch.setattr(scene, "export_scene", export)
    with pytest.raises(SystemExit) as caught:
        scene.main(["out", "--to", "colmap"])
    assert caught.value.code == 1
    assert capsys.readouterr().err == f"python -m endo3r.export.scene: error: {line}\n"


def test_no_access_to_a_path_the_user_named_is_2_for_a_command_and_for_the_export(monkeypatch, capsys):
    denied = PermissionError(errno.EACCES, "Permission denied", "clip.mp4")  # opening an input, not writing out=

    def command(argv):
        raise denied

    assert run_cli(command, "endo3r.fake", []) == 2
    assert capsys.readouterr().err == "endo3r.fake: error: [Errno 13] Permission denied: 'clip.mp4'\n"

    def export(*args, **kwargs):
        raise denied

    monkeypatch.setattr(scene, "export_scene", export)
    with pytest.raises(SystemExit) as caught:
        scene.main(["out"])
    assert caught.value.code == 2
    assert "error: [Errno 13] Permission denied: 'clip.mp4'" in capsys.readouterr().err


def test_a_finished_run_that_cannot_replace_out_keeps_the_mark_of_a_failed_write(tmp_path, capsys):
    # what `chattr +i out` gives the swap's rename aside: EPERM, a PermissionError, restated with where the run went
    from endo3r.export.writer import _kept_error

    out, kept = tmp_path / "out", tmp_path / ".out.unfinished-x"
    err = _kept_error(PermissionError(errno.EPERM, "Operation not permitted"), out, kept, finished=True)
    assert type(err) is PermissionError and err.errno == errno.EPERM

    def command(argv):
        raise err

    assert run_cli(command, "endo3r.fake", []) == 1
    assert f"the finished run is kept in {kept}" in capsys.readouterr().err
