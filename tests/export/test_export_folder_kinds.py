"""A reconstruction folder whose files are of the wrong kind is refused naming the path and what it is, for the
export and the viewer alike (exit status 2, one line): a folder named meta.json or K.txt gave a bare
"[Errno 21] Is a directory" (a traceback in the viewer), a folder named trajectory.txt "missing TUM ground-truth
trajectory", a FIFO named meta.json hung the export reading it, and an empty folder was named by the first of its
missing files."""

from __future__ import annotations

import os
import shutil

import pytest

import endo3r.export.view as view
from endo3r.export.scene import load_reconstruction_folder


@pytest.mark.parametrize(
    ("name", "what"),
    [
        ("meta.json", "meta.json (written when the reconstruction finished)"),
        ("K.txt", "K.txt (3x3 intrinsics)"),
        ("trajectory.txt", "trajectory.txt (TUM camera-to-world)"),
        ("points.ply", "points.ply (fused point cloud)"),
    ],
)
def test_a_folder_where_a_file_belongs_is_named(folder, name, what):
    (folder / name).unlink()
    (folder / name).mkdir()
    with pytest.raises(ValueError) as err:
        load_reconstruction_folder(folder)
    assert str(err.value) == f"{folder / name}: is a folder, expected the file {what}"


def test_a_fifo_named_meta_json_is_refused_not_read(folder):
    (folder / "meta.json").unlink()
    os.mkfifo(folder / "meta.json")  # opening it for reading would wait for a writer forever
    with pytest.raises(ValueError, match=r"meta.json: is a FIFO \(named pipe\), expected the file meta.json"):
        load_reconstruction_folder(folder)


def test_an_empty_folder_is_called_empty(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty: an empty folder \(expected the out= folder of endo3r"):
        load_reconstruction_folder(tmp_path / "empty")


def test_a_file_named_images_and_a_folder_named_like_a_frame_are_named(folder):
    (folder / "images" / "000001.png").unlink()
    (folder / "images" / "000001.png").mkdir()
    with pytest.raises(FileNotFoundError, match=r"missing 1 of 3 frames \(e.g. 000001.png, which is a folder\)"):
        load_reconstruction_folder(folder)
    shutil.rmtree(folder / "images")
    (folder / "images").write_text("x")
    with pytest.raises(ValueError, match=rf"{folder / 'images'}: is a file, expected the folder of the input frames"):
        load_reconstruction_folder(folder)


def test_the_viewer_refuses_such_a_folder_with_one_line_and_status_2(folder, capsys):
    (folder / "meta.json").unlink()
    (folder / "meta.json").mkdir()
    with pytest.raises(SystemExit) as caught:
        view.main([str(folder)])
    assert caught.value.code == 2
    assert capsys.readouterr().err == (
        f"python -m endo3r.export.view: error: {folder / 'meta.json'}: is a folder, expected the file meta.json "
        "(written when the reconstruction finished)\n"
    )


@pytest.mark.parametrize("inside", ["images", "depth", "colmap/sparse/0"])
def test_a_folder_inside_a_reconstruction_folder_names_the_one_to_pass(folder, inside):
    (folder / inside).mkdir(parents=True, exist_ok=True)
    with pytest.raises(FileNotFoundError) as err:  # it said "missing meta.json" (or "an empty folder")
        load_reconstruction_folder(folder / inside)
    assert (
        str(err.value)
        == f"{folder / inside}: a folder inside the reconstruction folder {folder}, not one itself; pass {folder}"
    )
