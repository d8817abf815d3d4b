"""`check-data` on the usual layout mistakes: a root one level off, an empty root, a sequence folder that lost the
file that makes it a sequence (it used to vanish from the listing without a word)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from endo3r.data.c3vd import C3vdDataset
from endo3r.data.check import check_dataset, main
from endo3r.data.endomapper import EndomapperDataset
from endo3r.data.layouts import write_layout
from endo3r.data.scared import ScaredDataset
from endo3r.data.stereomis import StereoMisDataset


@pytest.fixture(scope="module")
def hamlyn_root(clip_rect, tmp_path_factory):
    root = tmp_path_factory.mktemp("raw") / "hamlyn"
    write_layout(clip_rect, "hamlyn", root, index=1)
    write_layout(clip_rect, "hamlyn", root, index=2)
    return root


@pytest.fixture(scope="module")
def scared_root(clip, tmp_path_factory):
    root = tmp_path_factory.mktemp("raw") / "scared"
    write_layout(clip, "scared", root, index=1, archives=False)
    write_layout(clip, "scared", root, index=2, archives=False)
    return root


@pytest.mark.parametrize("where", ["parent", "sequence folder"])
def test_root_one_level_off_names_the_real_root(hamlyn_root, where):
    wrong = hamlyn_root.parent if where == "parent" else hamlyn_root / "rectified01"
    reports, issue = check_dataset("hamlyn", root=str(wrong))
    assert reports == [] and issue.fatal
    assert "no sequence folders match 'rectified*'" in issue.message and "endo3r/data/hamlyn.py" in issue.message
    assert f"{hamlyn_root} holds 2 hamlyn sequence(s)" in issue.message
    assert f"dataset=hamlyn root={hamlyn_root}" in issue.message


def test_two_level_layout_from_inside_a_keyframe_folder(scared_root):
    _, issue = check_dataset("scared", root=str(scared_root / "dataset_1" / "keyframe_1"))
    assert f"{scared_root} holds 2 scared sequence(s)" in issue.message


def test_env_raw_set_to_the_dataset_folder_itself(hamlyn_root, monkeypatch):
    monkeypatch.setenv("ENDO3R_RAW", str(hamlyn_root))  # yaml root = ${ENDO3R_RAW}/hamlyn: one level too deep
    _, issue = check_dataset("hamlyn")
    assert f"raw folder {hamlyn_root / 'hamlyn'} does not exist" in issue.message
    assert f"{hamlyn_root} holds 2 hamlyn sequence(s)" in issue.message


def test_empty_root_is_called_empty(tmp_path):
    (tmp_path / ".DS_Store").write_text("")  # hidden files do not make a folder less empty
    _, issue = check_dataset("c3vd", root=str(tmp_path))
    assert issue.message == f"raw folder {tmp_path} is empty (layout read: see endo3r/data/c3vd.py)"


def test_unrelated_folder_gets_no_hint(tmp_path):
    (tmp_path / "notes").mkdir()
    _, issue = check_dataset("hamlyn", root=str(tmp_path))
    assert "no sequence folders match" in issue.message and "holds" not in issue.message


def test_sequence_that_lost_its_video_is_reported_not_dropped(scared_root, tmp_path, capsys):
    root = tmp_path / "scared"
    shutil.copytree(scared_root, root)
    (root / "dataset_2" / "keyframe_1" / "data" / "rgb.mp4").unlink()
    reports, note = check_dataset("scared", root=str(root))
    assert [r.id for r in reports] == ["dataset1_keyframe1"] and reports[0].ok
    assert not note.fatal and note.skipped == 1
    assert f"{root / 'dataset_2' / 'keyframe_1'}: no data/rgb.mp4" in note.message
    # not fatal (the release's single-frame keyframes have no video either), but said in the summary
    assert main(["dataset=scared", f"root={root}"]) == 0
    out = capsys.readouterr().out
    assert "1 of 1 sequences ok; 1 folder(s) not read as sequences (see the table)" in out
    assert "dataset_2" in out


def _touch(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("")


def test_skipped_folders_of_each_adapter(tmp_path):
    c3vd = tmp_path / "c3vd"
    _touch(c3vd / "seq1" / "pose.txt")
    (c3vd / "seq2").mkdir()
    (c3vd / ".cache").mkdir()  # hidden: never a sequence
    assert C3vdDataset(c3vd).skipped_folders() == [(c3vd / "seq2", "no pose.txt")]
    assert C3vdDataset(c3vd, {"sequences": ["seq1"]}).skipped_folders() == []

    em = tmp_path / "endomapper"
    (em / "a" / "sparse" / "0").mkdir(parents=True)
    (em / "b" / "images").mkdir(parents=True)
    assert EndomapperDataset(em).skipped_folders() == [(em / "b", "no COLMAP model folder sparse/0")]

    sm = tmp_path / "stereomis"
    _touch(sm / "P1" / "StereoCalibration.ini")
    (sm / "P2").mkdir()
    ((folder, why),) = StereoMisDataset(sm).skipped_folders()
    assert folder == sm / "P2" and why.startswith("no StereoCalibration.ini")
    (sm / "sequences.txt").write_text("sequence\nP1\n")  # an explicit listing decides: nothing is skipped
    assert StereoMisDataset(sm).skipped_folders() == []

    sc = tmp_path / "scared"
    _touch(sc / "dataset_1" / "keyframe_1" / "data" / "rgb.mp4")
    (sc / "dataset_2" / "keyframe_1").mkdir(parents=True)
    (sc / "dataset_3").mkdir()
    got = ScaredDataset(sc).skipped_folders()
    assert [p for p, _ in got] == [sc / "dataset_2" / "keyframe_1", sc / "dataset_3"]
    assert got[0][1].startswith("no data/rgb.mp4") and got[1][1] == "no keyframe folders matching 'keyframe*'"
    assert C3vdDataset(tmp_path / "absent").skipped_folders() == []
