"""A rerun into a finished out= is staged beside it and swapped in whole: a failed rerun leaves the previous run
byte-identical, a finished one replaces every file of it (its exports too) but keeps the user's own files, and the
leftovers of a killed run or a second run at the same time are dealt with."""

from __future__ import annotations

import os

import cv2
import pytest
from _gt_folder import gt_results, noise_frames, write_folder

from endo3r.data.schema import DataError
from endo3r.export.scene import export_scene, load_reconstruction_folder
from endo3r.export.writer import ResultWriter, save_results

TINY = ["random_init=true", "model=tiny", "policy=spann3r", "flow=null", "preview=false"]
TINY += ["pnp={backend: pycolmap, max_points: 200}"]


@pytest.fixture(scope="module")
def clip():
    return gt_results(fov_circle=True)  # with a fov mask, so the exports write masks/ and colmap/masks/ too


def _snapshot(folder):
    """Every file (bytes) and link (target) under `folder`, by relative path."""
    snap = {}
    for root, dirs, files in os.walk(folder):
        for name in files + [d for d in dirs if os.path.islink(os.path.join(root, d))]:
            path = os.path.join(root, name)
            rel = os.path.relpath(path, folder)
            snap[rel] = ("link", os.readlink(path)) if os.path.islink(path) else open(path, "rb").read()
    return snap


def _siblings(out):
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def _finished_run_with_user_files(clip, out):
    write_folder(clip, out)
    export_scene(out, ["colmap", "nerfstudio"])
    (out / "notes.txt").write_text("my notes")
    (out / "clips").mkdir()
    (out / "clips" / "case1.mp4").write_bytes(b"not really a video")
    (out / "depth" / "README").write_text("my note on the depth maps")
    (out / "masks" / "tool.png").write_bytes(b"my own mask")  # beside the export's masks, not one of its names
    return _snapshot(out)


def _failing(results, at):
    for r in results:
        if r.index == at:
            raise DataError(f"frame {at}: not a readable image")
        yield r


def test_a_failed_rerun_leaves_the_finished_run_byte_identical(clip, tmp_path, caplog):
    out = tmp_path / "out"
    before = _finished_run_with_user_files(clip, out)
    assert {"meta.json", "transforms.json", "colmap/sparse/0/cameras.bin", "masks/000000.png"} <= set(before)
    with caplog.at_level("INFO", logger="endo3r.export.staging"), pytest.raises(DataError, match="frame 1"):
        save_results(_failing(clip, at=1), out, fps=25.0)
    assert _snapshot(out) == before
    assert _siblings(out) == []  # the staging folder is gone, and the log says where it was
    assert any(".out.partial-" in r.getMessage() and "removed" in r.getMessage() for r in caplog.records)
    assert len(load_reconstruction_folder(out).indices) == 3


def test_a_writer_dropped_without_close_leaves_no_staging_folder(clip, tmp_path):
    out = tmp_path / "out"
    before = _finished_run_with_user_files(clip, out)
    writer = ResultWriter(out, preview=True, fps=25.0)  # as reconstruct.py leaves it when a frame fails
    writer.add(clip[0])
    staged = writer.folder
    assert staged.is_dir()
    del writer  # collected: its finalizer removes the staging folder
    assert not staged.exists() and _siblings(out) == [] and _snapshot(out) == before


def test_a_finished_rerun_replaces_every_file_of_the_old_run_but_keeps_the_users(clip, tmp_path, caplog):
    out = tmp_path / "out"
    before = _finished_run_with_user_files(clip, out)
    with caplog.at_level("INFO", logger="endo3r.export.staging"):
        meta = write_folder(clip[:2], out)
    # the log names what it kept (the first three, sorted; a folder once), so nobody wonders which files were "theirs"
    assert f"{out}: kept clips/, depth/README, masks/tool.png and 1 more (not written by the run)" in caplog.text
    after = _snapshot(out)
    assert meta["frames"] == 2 and _siblings(out) == []
    mine = ["notes.txt", "clips/case1.mp4", "depth/README", "masks/tool.png"]
    assert {k: after[k] for k in mine} == {k: before[k] for k in mine}
    # nothing of the old run is left: not its third frame, nor its exports of three cameras
    run_files = {
        "meta.json", "K.txt", "points.ply", "trajectory.txt", "fov_mask.png",
        *(f"depth/{i:06d}.{e}" for i in range(2) for e in ("npy", "png")), "images/000000.png", "images/000001.png",
    }  # fmt: skip
    assert set(after) == run_files | set(mine)
    assert not (out / "colmap").exists()  # it held only the export's model, masks and link
    assert len((out / "trajectory.txt").read_text().splitlines()) == 2
    assert after["meta.json"] != before["meta.json"] and len(load_reconstruction_folder(out).indices) == 2


def test_a_stale_staging_folder_of_a_killed_run_does_not_break_the_next(clip, tmp_path, caplog):
    out = tmp_path / "out"
    write_folder(clip, out)
    stale = tmp_path / ".out.partial-999999-deadbeef"  # a kill -9 leaves it unlocked, with a frame in it
    (stale / "depth").mkdir(parents=True)
    (stale / "depth" / "000000.npy").write_bytes(b"half a run")
    empty = tmp_path / ".out.partial-999998-deadbeef"  # killed before its first frame
    (empty / "depth").mkdir(parents=True)
    (empty / "trajectory.txt").write_text("")
    with caplog.at_level("WARNING", logger="endo3r.export.staging"):
        meta = write_folder(clip[:2], out)
    kept = tmp_path / ".out.unfinished-999999-deadbeef"  # frames are kept, under a name no run removes
    assert meta["frames"] == 2 and not stale.exists() and not empty.exists()
    assert _siblings(out) == [kept.name] and (kept / "depth" / "000000.npy").read_bytes() == b"half a run"
    assert any(str(kept) in r.getMessage() and "delete" in r.getMessage() for r in caplog.records)
    assert sorted(p.name for p in (out / "depth").iterdir()) == [
        f"{i:06d}.{e}" for i in range(2) for e in ("npy", "png")
    ]
    assert write_folder(clip, out)["frames"] == 3 and _siblings(out) == [kept.name]  # and later runs leave it


def test_a_live_run_killed_by_a_hang_up_keeps_its_frames_for_the_next_run_to_set_aside(tmp_path):
    import signal
    import subprocess
    import sys
    import textwrap

    out = tmp_path / "live"
    child = textwrap.dedent(f"""
        import os, signal, sys
        signal.signal(signal.SIGHUP, signal.SIG_DFL)  # a pytest under nohup passes its children SIGHUP ignored
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from _gt_folder import gt_results
        from endo3r.export.writer import ResultWriter
        w = ResultWriter({str(out)!r}, preview=False)
        for r in gt_results():
            w.add(r)
        os.kill(os.getpid(), signal.SIGHUP)
    """)
    assert subprocess.run([sys.executable, "-c", child]).returncode == -signal.SIGHUP
    (partial,) = _siblings(out)
    ResultWriter(out, preview=False).abort()  # the next run into the same out=
    assert _siblings(out) == [partial.replace(".partial-", ".unfinished-")]
    kept = tmp_path / _siblings(out)[0]
    assert len((kept / "trajectory.txt").read_text().splitlines()) == 3 and len(list((kept / "depth").iterdir())) == 6


def test_a_swap_cut_between_its_two_renames_puts_the_previous_run_back(clip, tmp_path):
    out = tmp_path / "out"
    before = _finished_run_with_user_files(clip, out)
    os.rename(out, tmp_path / ".out.replaced-999999-deadbeef")  # killed between the swap's two renames
    writer = ResultWriter(out, preview=False, fps=25.0)
    assert _snapshot(out) == before  # put back before anything else
    writer.abort()
    assert _snapshot(out) == before and _siblings(out) == []


def test_a_swap_cut_between_its_two_renames_after_a_finished_run_completes_it(clip, tmp_path):
    out = tmp_path / "out"
    write_folder(clip[:2], out)
    write_folder(clip, tmp_path / "new")  # finished: meta.json written, as `close()` does before the swap
    new = _snapshot(tmp_path / "new")
    os.rename(out, tmp_path / ".out.replaced-999999-deadbeef")  # killed between the swap's two renames
    os.rename(tmp_path / "new", tmp_path / ".out.partial-999999-deadbeef")
    ResultWriter(out, preview=False, fps=25.0).abort()
    assert _snapshot(out) == new and _siblings(out) == []
    # an unfinished staging folder of the same tag (no meta.json) is not swapped in: the previous run goes back
    os.rename(out, tmp_path / ".out.replaced-999999-cafecafe")
    (tmp_path / ".out.partial-999999-cafecafe" / "depth").mkdir(parents=True)
    (tmp_path / ".out.partial-999999-cafecafe" / "depth" / "000000.npy").write_bytes(b"a frame")
    ResultWriter(out, preview=False, fps=25.0).abort()
    assert _snapshot(out) == new and _siblings(out) == [".out.unfinished-999999-cafecafe"]


def test_a_second_ctrl_c_while_an_interrupted_run_is_finished_keeps_its_frames(clip, tmp_path, monkeypatch):
    import endo3r.export.writer as writer_module

    out = tmp_path / "out"
    write_folder(clip[:2], out)
    before = _snapshot(out)
    writer = ResultWriter(out, preview=False, fps=25.0)
    for r in clip:
        writer.add(r)

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt  # the user's second Ctrl-C lands while points.ply is written

    monkeypatch.setattr(writer_module, "write_ply", ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        writer.close(interrupted=True)
    assert _snapshot(out) == before  # the previous run is untouched
    (kept,) = _siblings(out)
    assert kept.startswith(".out.unfinished-")
    assert len((tmp_path / kept / "trajectory.txt").read_text().splitlines()) == 3
    assert sorted(p.name for p in (tmp_path / kept / "depth").iterdir()) == [
        f"{i:06d}.{e}" for i in range(3) for e in ("npy", "png")
    ]


def test_a_ctrl_c_while_the_previous_run_is_removed_leaves_the_new_run_in_place(clip, tmp_path, monkeypatch, caplog):
    import endo3r.export.staging as staging

    out = tmp_path / "out"
    write_folder(clip[:2], out)
    writer = ResultWriter(out, preview=False, fps=25.0)
    for r in clip:
        writer.add(r)
    real = staging.shutil.rmtree

    def rmtree(path, *args, **kwargs):
        if ".replaced-" in str(path) and not kwargs.get("ignore_errors"):
            raise KeyboardInterrupt
        return real(path, *args, **kwargs)

    monkeypatch.setattr(staging.shutil, "rmtree", rmtree)
    with caplog.at_level("INFO", logger="endo3r.export.staging"), pytest.raises(KeyboardInterrupt):
        writer.close(interrupted=True)  # the stop is raised again once the run is in place: the command ends there
    assert writer.folder == out and writer.kept is None and len(load_reconstruction_folder(out).indices) == 3
    assert "the new run is in place" in caplog.text and "as it was" not in caplog.text
    (left,) = _siblings(out)
    assert left.startswith(".out.replaced-")
    monkeypatch.setattr(staging.shutil, "rmtree", real)
    write_folder(clip, out)
    assert _siblings(out) == []  # the next run removes the leftover


def test_out_at_or_above_the_working_folder_is_refused_up_front(clip, tmp_path, monkeypatch):
    work = tmp_path / "case"
    work.mkdir()
    monkeypatch.chdir(work)
    for given in (".", str(work), "..", str(tmp_path)):
        with pytest.raises(ValueError, match=rf"{given}: is the working folder .* or above it"):
            ResultWriter(given, preview=False)
    assert os.listdir(work) == [] and os.listdir(tmp_path) == ["case"]
    assert write_folder(clip, "sub")["frames"] == 3  # a folder inside it is fine


def test_a_second_run_into_the_same_out_is_refused_while_the_first_runs(clip, tmp_path):
    out = tmp_path / "out"
    first = ResultWriter(out, preview=False, fps=25.0)
    first.add(clip[0])
    with pytest.raises(ValueError, match=rf"another run \(pid {os.getpid()}\) is writing into it"):
        ResultWriter(out, preview=False, fps=25.0)
    assert [first.folder.name] == _siblings(out)  # the refused one left nothing
    first.add(clip[1])
    assert first.close()["frames"] == 2 and _siblings(out) == []
    assert write_folder(clip, out)["frames"] == 3  # and once it finished, the next run goes ahead


def test_a_symlinked_out_stays_a_link_to_the_new_run(clip, tmp_path):
    real = tmp_path / "real"
    write_folder(clip, real)
    (tmp_path / "link").symlink_to(real, target_is_directory=True)
    write_folder(clip[:2], tmp_path / "link")
    assert (tmp_path / "link").is_symlink() and len(load_reconstruction_folder(real).indices) == 2


def test_reconstruct_cli_with_a_corrupt_frame_keeps_the_previous_run(tmp_path, capsys):
    from endo3r.reconstruct import cli

    frames = noise_frames(tmp_path / "frames", 4, seed=1)
    out = tmp_path / "out"
    assert cli([f"input={frames}", f"out={out}", *TINY]) == 0
    before = _snapshot(out)
    (frames / "002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"x" * 50)  # a copy cut short
    assert cli([f"input={frames}", f"out={out}", *TINY]) == 2
    assert "002.png" in capsys.readouterr().err
    assert _snapshot(out) == before and _siblings(out) == []
    cv2.imwrite(str(frames / "002.png"), cv2.imread(str(frames / "001.png")))
    assert cli([f"input={frames}", f"out={out}", *TINY]) == 0 and _siblings(out) == []


def test_an_aborted_first_run_leaves_no_folder_and_no_parents_it_made(clip, tmp_path):
    writer = ResultWriter(tmp_path / "new" / "deeper" / "out", preview=False, fps=25.0)
    writer.add(clip[0])
    writer.abort()
    assert list(tmp_path.iterdir()) == []


def test_an_entry_at_a_name_the_run_writes_but_of_another_type_is_refused_before_writing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "depth").write_text("a file where the run puts its depth folder")
    with pytest.raises(ValueError, match=r"out/depth: is a file"):
        ResultWriter(out, preview=False)
    (out / "depth").unlink()
    (out / "meta.json").mkdir()
    with pytest.raises(ValueError, match=r"out/meta.json: is a folder"):
        ResultWriter(out, preview=False)
    assert _siblings(out) == [] and [p.name for p in out.iterdir()] == ["meta.json"]


@pytest.mark.parametrize("name", ["frames/x", "", ".."])
def test_own_names_must_be_top_level_entries(tmp_path, name):
    # `own` marks whole top-level entries as the run's: a nested or empty name would reach into another folder
    with pytest.raises(ValueError, match=r"own= takes top-level names"):
        ResultWriter(tmp_path / "out", own=(name,))
    assert not (tmp_path / "out").exists()
