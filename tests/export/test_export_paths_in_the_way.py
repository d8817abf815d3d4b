"""A path the export writes that holds something of another kind (a file named colmap, a folder named
transforms.json, a FIFO, a link to nothing) is refused before anything is written, with one line naming it, what is
there and what belongs there, exit status 2: the user's folder holds it, nothing the machine failed at (as the
writer refuses a file named depth in out=). It used to be a bare "[Errno 20] Not a directory" (naming the export's
own temporary, 0.partial), after the COLMAP model was already written for a bad transforms.json, or a traceback
for a link at colmap/sparse/0. The link colmap/images is made relative from where colmap/ really is, and a stale
one is replaced."""

from __future__ import annotations

import logging
import os

import numpy as np
import pycolmap
import pytest
from _gt_folder import gt_results, write_folder

import endo3r.export.scene as scene
from endo3r.export.colmap import write_colmap
from endo3r.export.scene import export_scene
from endo3r.export.staging import Kind, PathKind, check_file_target, check_folder_target, describe, what_is_at


def _refused(folder, formats, *words):
    """The export of `formats` refuses `folder` with a ValueError holding every word, having written nothing."""
    before = sorted(p.name for p in folder.iterdir())
    with pytest.raises(ValueError) as err:
        export_scene(folder, formats)
    assert all(w in str(err.value) for w in words), str(err.value)
    assert sorted(p.name for p in folder.iterdir()) == before  # neither format wrote anything


def test_a_file_named_colmap_is_refused_up_front_with_one_line_and_status_2(folder, capsys):
    (folder / "colmap").write_text("notes")
    _refused(folder, ["nerfstudio", "colmap"], f"{folder / 'colmap'}: is a file; expected a folder or nothing there")
    with pytest.raises(SystemExit) as caught:
        scene.main([str(folder)])
    assert caught.value.code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"python -m endo3r.export.scene: error: {folder / 'colmap'}: is a file")
    assert "Errno" not in line
    assert (folder / "colmap").read_text() == "notes"


@pytest.mark.parametrize("where", ["colmap/sparse", "colmap/sparse/0"])
def test_a_file_inside_colmap_where_the_model_goes_is_refused(folder, where):
    (folder / where).parent.mkdir(parents=True, exist_ok=True)
    (folder / where).write_text("x")
    _refused(folder, ["colmap"], f"{folder / where}: is a file", "the COLMAP model")
    assert not (folder / "colmap" / "sparse" / "0.partial").exists()


def test_a_link_at_the_model_folder_is_refused_and_left_as_it_is(folder, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (folder / "colmap" / "sparse").mkdir(parents=True)
    os.symlink(elsewhere, folder / "colmap" / "sparse" / "0")  # a rename would replace the link, not write through it
    _refused(folder, ["colmap"], "colmap/sparse/0: is a link to a folder", "expected a folder (not a link)")
    assert os.readlink(folder / "colmap" / "sparse" / "0") == str(elsewhere) and not any(elsewhere.iterdir())


def test_a_link_to_nothing_named_colmap_is_refused_naming_its_target(folder, tmp_path):
    os.symlink(tmp_path / "gone", folder / "colmap")
    _refused(folder, ["colmap"], f"is a link to {tmp_path / 'gone'}, which does not exist")
    assert not (tmp_path / "gone").exists()


def test_a_file_at_colmap_images_is_refused(folder):
    (folder / "colmap").mkdir()
    (folder / "colmap" / "images").write_text("x")  # the COLMAP project's frames would silently be missing
    _refused(folder, ["colmap"], f"{folder / 'colmap' / 'images'}: is a file", "links it to ../images")


def test_a_folder_or_a_fifo_named_transforms_json_is_refused_and_left_as_it_is(folder):
    (folder / "transforms.json").mkdir()
    _refused(folder, ["colmap", "nerfstudio"], "transforms.json: is a folder; expected a regular file or nothing")
    assert not (folder / "colmap").exists()  # refused before the first format was written
    (folder / "transforms.json").rmdir()
    os.mkfifo(folder / "transforms.json")
    _refused(folder, ["nerfstudio"], "transforms.json: is a FIFO (named pipe)")
    assert not (folder / "transforms.json").is_file()


def test_a_file_named_masks_is_refused_when_the_folder_has_a_mask(tmp_path):
    folder = tmp_path / "rec"
    write_folder(gt_results(fov_circle=True), folder)
    (folder / "masks").write_text("x")
    _refused(folder, ["nerfstudio"], f"{folder / 'masks'}: is a file", "field-of-view masks")
    (folder / "masks").unlink()
    (folder / "colmap").mkdir()
    (folder / "colmap" / "masks").write_text("x")
    _refused(folder, ["colmap"], f"{folder / 'colmap' / 'masks'}: is a file", "COLMAP's field-of-view masks")


def test_a_colmap_that_links_to_a_folder_elsewhere_gets_a_link_to_this_runs_frames(folder, tmp_path):
    elsewhere = tmp_path / "disk2" / "colmap"
    elsewhere.mkdir(parents=True)
    os.symlink(elsewhere, folder / "colmap")
    sparse = export_scene(folder, ["colmap"])["colmap"]
    assert pycolmap.Reconstruction(str(sparse)).num_images() == 3
    assert (elsewhere / "sparse" / "0" / "images.bin").is_file()
    # `../images` would have named disk2/images; the link leads to the run's frames from either side
    assert os.readlink(elsewhere / "images") == os.path.relpath(folder / "images", elsewhere)
    assert (elsewhere / "images" / "000000.png").samefile(folder / "images" / "000000.png")


def test_a_stale_link_at_colmap_images_is_replaced(folder, tmp_path, caplog):
    (folder / "colmap").mkdir()
    os.symlink(tmp_path / "old_frames", folder / "colmap" / "images")  # a link to nothing: os.symlink said "exists"
    with caplog.at_level(logging.WARNING, logger="endo3r.export.scene"):
        export_scene(folder, ["colmap"])
    assert "cannot link" not in caplog.text
    assert os.readlink(folder / "colmap" / "images") == os.path.join("..", "images")
    assert (folder / "colmap" / "images" / "000002.png").is_file()


def test_a_leftover_temporary_of_any_kind_is_replaced(folder):
    (folder / "colmap" / "sparse").mkdir(parents=True)
    (folder / "colmap" / "sparse" / "0.partial").write_text("x")  # the export's own name: it used to stop at it
    sparse = export_scene(folder, ["colmap"])["colmap"]
    assert pycolmap.Reconstruction(str(sparse)).num_images() == 3
    assert not (folder / "colmap" / "sparse" / "0.partial").exists()


def test_write_colmap_names_a_file_above_the_model(tmp_path):
    (tmp_path / "colmap").write_text("x")
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    with pytest.raises(ValueError, match=rf"{tmp_path / 'colmap'}: is a file; expected a folder"):
        write_colmap(tmp_path / "colmap" / "sparse" / "0", K, (48, 64), np.eye(4)[None], ["000000.png"])


def test_a_link_to_nothing_whose_text_reads_like_a_folder_is_still_refused(folder):
    # the decision used to be made on the message's words: "a link to a folder, which was moved, which does not
    # exist" starts with "a link to a folder", so the export went on and failed at mkdir colmap/sparse (ENOENT)
    os.symlink("a folder, which was moved", folder / "colmap")
    _refused(folder, ["colmap"], "is a link to a folder, which was moved, which does not exist")
    assert os.readlink(folder / "colmap") == "a folder, which was moved"


def test_what_is_at_names_the_kind_and_the_links_text_apart(tmp_path):
    (tmp_path / "d").mkdir()
    os.symlink("d", tmp_path / "to_d")
    os.symlink("a file", tmp_path / "to_nothing")
    os.symlink("loop", tmp_path / "loop")
    assert what_is_at(tmp_path / "d") == PathKind(Kind.FOLDER)
    assert what_is_at(tmp_path / "to_d") == PathKind(Kind.FOLDER, "d")
    assert what_is_at(tmp_path / "to_nothing") == PathKind(Kind.NOTHING, "a file")
    assert what_is_at(tmp_path / "loop") == PathKind(Kind.LOOP, "loop")
    assert what_is_at(tmp_path / "none") == PathKind(Kind.NOTHING)
    assert describe(what_is_at(tmp_path / "to_d")) == "a link to a folder (d)"
    assert describe(what_is_at(tmp_path / "to_nothing")) == "a link to a file, which does not exist"
    check_file_target(tmp_path / "to_nothing", "x")  # a dangling link is only a name for the rename to replace
    with pytest.raises(ValueError, match="is a link to a folder \\(d\\); expected a regular file"):
        check_file_target(tmp_path / "to_d", "x")
    with pytest.raises(ValueError, match="which leads back to itself"):
        check_folder_target(tmp_path / "loop", "x")


def test_a_users_link_at_colmap_images_to_another_existing_folder_is_kept(folder, tmp_path):
    full_res = tmp_path / "full_res_frames"
    full_res.mkdir()
    (folder / "colmap").mkdir()
    os.symlink(full_res, folder / "colmap" / "images")
    sparse = export_scene(folder, ["colmap"])["colmap"]
    assert pycolmap.Reconstruction(str(sparse)).num_images() == 3
    assert os.readlink(folder / "colmap" / "images") == str(full_res)


def test_an_absolute_link_to_the_runs_own_images_is_made_relative(folder):
    (folder / "colmap").mkdir()
    os.symlink(folder / "images", folder / "colmap" / "images")  # breaks when the folder is moved
    export_scene(folder, ["colmap"])
    assert os.readlink(folder / "colmap" / "images") == os.path.join("..", "images")


def test_a_link_to_a_file_at_colmap_images_is_refused(folder):
    (folder / "colmap").mkdir()
    os.symlink(os.path.join("..", "meta.json"), folder / "colmap" / "images")
    _refused(folder, ["colmap"], "colmap/images: is a link to a file (../meta.json)", "links it to ../images")
