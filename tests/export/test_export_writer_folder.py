"""The reconstruction folder as a whole: a rerun into an existing out=, interruptions, and bad inputs or options."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from _gt_folder import gt_results, noise_frames, write_folder

import endo3r.export.writer as writer_mod
from endo3r.export.scene import export_scene, load_reconstruction_folder
from endo3r.export.writer import ResultWriter

TINY = ["random_init=true", "model=tiny", "policy=spann3r", "flow=null", "preview=false"]
# pycolmap's adaptive RANSAC finds cameras even for random weights (OpenCV's 20 iterations do not), so the exports,
# which leave out frames whose camera fit failed, have frames to write
TINY += ["pnp={backend: pycolmap, max_points: 200}"]


@pytest.fixture(scope="module")
def clip_results():
    return gt_results(fov_circle=False)


def _frame_files(out):
    return sorted(p.name for p in (out / "depth").iterdir()), sorted(p.name for p in (out / "images").iterdir())


def test_a_shorter_rerun_leaves_no_frame_or_export_of_the_longer_one(clip_results, tmp_path):
    write_folder(clip_results, tmp_path)
    export_scene(tmp_path, ["colmap", "nerfstudio"])
    meta = write_folder(clip_results[:2], tmp_path)
    depth, images = _frame_files(tmp_path)
    assert depth == ["000000.npy", "000000.png", "000001.npy", "000001.png"]
    assert images == ["000000.png", "000001.png"] and meta["frames"] == 2
    # the old exports paired the new frames with the old run's cameras
    assert not (tmp_path / "transforms.json").exists() and not (tmp_path / "colmap" / "sparse" / "0").exists()
    assert len(load_reconstruction_folder(tmp_path).indices) == 2


def test_a_rerun_in_progress_leaves_the_finished_folder_readable(clip_results, tmp_path):
    write_folder(clip_results, tmp_path)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    writer = ResultWriter(tmp_path, preview=True, fps=25.0)
    writer.add(clip_results[0])
    # the new frames go to a hidden sibling; out= is still the previous, finished run
    assert writer.folder.parent == tmp_path.parent and writer.folder.name.startswith(f".{tmp_path.name}.partial-")
    assert (writer.folder / "depth" / "000000.npy").is_file() and not (writer.folder / "meta.json").exists()
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    assert len(load_reconstruction_folder(tmp_path).indices) == 3
    assert not (writer.folder / "preview.mp4").exists()  # an unfinished mp4 has no index: it waits under a hidden name
    writer.add(clip_results[1])
    meta = writer.close()
    assert meta["frames"] == 2 and meta["preview"] and writer.folder == tmp_path
    cap = cv2.VideoCapture(str(tmp_path / "preview.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 2
    cap.release()
    assert not [p for p in tmp_path.rglob("*") if "partial" in p.name or p.name.endswith(".tmp")]
    assert not [p for p in tmp_path.parent.iterdir() if p.name.startswith(f".{tmp_path.name}.")]


def test_an_add_cut_short_leaves_only_whole_frames(clip_results, tmp_path, monkeypatch):
    writer = ResultWriter(tmp_path, preview=False, fps=25.0)
    writer.add(clip_results[0])
    real = writer_mod._png_bytes

    def interrupt_at_the_frame_image(image, path):
        if path.parent.name == "images":
            raise KeyboardInterrupt
        return real(image, path)

    monkeypatch.setattr(writer_mod, "_png_bytes", interrupt_at_the_frame_image)
    with pytest.raises(KeyboardInterrupt):
        writer.add(clip_results[1])  # its depth files are written, its image and trajectory line are not
    monkeypatch.undo()
    meta = writer.close(interrupted=True)
    assert meta["frames"] == 1 and meta["interrupted"] is True
    assert _frame_files(tmp_path) == (["000000.npy", "000000.png"], ["000000.png"])
    folder = load_reconstruction_folder(tmp_path)
    np.testing.assert_allclose(folder.T_wc[0], clip_results[0].T_wc, atol=1e-6)


def test_reconstruct_cli_finishes_the_folder_on_ctrl_c(tmp_path, monkeypatch):
    from endo3r import reconstruct
    from endo3r.cli import Stopped

    frames = noise_frames(tmp_path / "frames", 5, seed=0)
    real_add, calls = ResultWriter.add, []

    def add_then_ctrl_c(self, r):
        calls.append(r.index)
        if len(calls) == 3:  # a live source is stopped by Ctrl-C, here while the third frame is written
            raise KeyboardInterrupt
        real_add(self, r)

    monkeypatch.setattr(reconstruct.ResultWriter, "add", add_then_ctrl_c)
    out = tmp_path / "out"
    # the folder is finished (and exported) first; then the Ctrl-C goes on as `Stopped`, for the exit status 130
    with pytest.raises(Stopped, match="interrupted after frame 1: the 2 frames so far are in"):
        reconstruct.main([f"input={frames}", f"out={out}", "export=[nerfstudio]", *TINY])
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frames"] == 2 and meta["interrupted"] is True
    assert (out / "K.txt").is_file() and (out / "points.ply").is_file()
    transforms = json.loads((out / "transforms.json").read_text())
    kept = [i for i in (0, 1) if i not in meta["pose_failed_frames"]]
    assert kept and [f["file_path"] for f in transforms["frames"]] == [f"images/{i:06d}.png" for i in kept]


def test_reconstruct_cli_with_an_unreadable_input_leaves_out_as_it_was(clip_results, tmp_path):
    from endo3r.reconstruct import main as reconstruct_main

    write_folder(clip_results, tmp_path)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    with pytest.raises(FileNotFoundError, match="missing.mp4"):
        reconstruct_main([f"input={tmp_path / 'missing.mp4'}", f"out={tmp_path}", *TINY])
    empty = tmp_path.parent / f"{tmp_path.name}_empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no images"):
        reconstruct_main([f"input={empty}", f"out={tmp_path}", *TINY])
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


def test_a_frame_rate_that_is_not_positive_is_refused(tmp_path):
    from endo3r.reconstruct import main as reconstruct_main

    with pytest.raises(ValueError, match="fps"):
        ResultWriter(tmp_path / "a", fps=0.0)
    with pytest.raises(ValueError, match="fps=0"):
        reconstruct_main([f"input={tmp_path}", f"out={tmp_path / 'b'}", "fps=0", *TINY])
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_plot_cli_reports_a_missing_or_malformed_trajectory(tmp_path, capsys):
    from endo3r.export.plot import main as plot_main

    assert plot_main([str(tmp_path)]) == 2
    (tmp_path / "trajectory.txt").write_text("0 1 2 3\n")
    assert plot_main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "missing estimated trajectory" in err and "expected 8" in err
