"""`skipped_folders()` through the shared `split_folders` helper: which folders are reported, and that a
`sequences` selection reports exactly the folders it would read (Endomapper: a segment id selects its folder;
SCARED: a dataset folder outside the selection is not reported)."""

from __future__ import annotations

from pathlib import Path

import pytest

from endo3r.data._common import split_folders
from endo3r.data.c3vd import C3vdDataset
from endo3r.data.endomapper import EndomapperDataset
from endo3r.data.scared import ScaredDataset
from endo3r.data.schema import DataError
from endo3r.data.stereomis import StereoMisDataset


def _touch(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("")


def test_split_folders_splits_visible_selected_folders_sorted(tmp_path):
    for name in ("s10", "s2", "s1"):
        (tmp_path / name).mkdir()
    _touch(tmp_path / "s1" / "mark")
    (tmp_path / ".hidden").mkdir()  # hidden: in neither list, even with a "*" glob
    _touch(tmp_path / ".hidden" / "mark")
    _touch(tmp_path / "s3")  # a file, not a folder
    has = lambda p: (p / "mark").is_file()  # noqa: E731
    assert split_folders(tmp_path, "s*", has) == ([tmp_path / "s1"], [tmp_path / "s10", tmp_path / "s2"])
    assert split_folders(tmp_path, "*", has) == ([tmp_path / "s1"], [tmp_path / "s10", tmp_path / "s2"])
    assert split_folders(tmp_path, "*", has, selected=lambda p: p.name == "s2") == ([], [tmp_path / "s2"])
    assert split_folders(tmp_path, "*", has, selected=lambda p: p.name == "s1") == ([tmp_path / "s1"], [])
    assert split_folders(tmp_path / "absent", "*", has) == ([], [])


def test_sequences_and_skipped_folders_partition_the_candidates(tmp_path):
    """What `sequences()` lists and what `skipped_folders()` reports come from one test: a hidden folder that has
    the identifying file is neither, a visible one without it is reported."""
    root = tmp_path / "c3vd"
    for name in ("seq1", ".cache", "._seq1"):
        _touch(root / name / "pose.txt")
    (root / "seq2").mkdir()
    adapter = C3vdDataset(root)
    assert [s.root for s in adapter.sequences()] == [root / "seq1"]
    assert adapter.skipped_folders() == [(root / "seq2", "no pose.txt")]
    sc = tmp_path / "scared"
    _touch(sc / ".dataset_1" / "keyframe_1" / "data" / "rgb.mp4")  # hidden: not a dataset folder even with `*`
    _touch(sc / "dataset_2" / ".keyframe_1" / "data" / "rgb.mp4")
    adapter = ScaredDataset(sc, {"dataset_glob": "*", "keyframe_glob": "*"})
    assert adapter.skipped_folders() == [(sc / "dataset_2", "no keyframe folders matching '*'")]
    with pytest.raises(DataError, match="no SCARED keyframe folders"):  # the hidden ones are no sequences either
        adapter.sequences()


def test_c3vd_and_stereomis_report_only_selected_folders(tmp_path):
    c3vd = tmp_path / "c3vd"
    (c3vd / "seq2").mkdir(parents=True)
    (c3vd / "seq3").mkdir()
    assert C3vdDataset(c3vd, {"sequences": ["seq3"]}).skipped_folders() == [(c3vd / "seq3", "no pose.txt")]
    sm = tmp_path / "stereomis"
    (sm / "P2").mkdir(parents=True)
    (sm / "P3").mkdir()
    assert [p for p, _ in StereoMisDataset(sm, {"sequences": ["P2"]}).skipped_folders()] == [sm / "P2"]


def test_endomapper_segment_id_selects_its_folder(tmp_path):
    root = tmp_path / "endomapper"
    (root / "case1" / "images").mkdir(parents=True)  # lost its model
    (root / "case2" / "images").mkdir(parents=True)
    why = "no COLMAP model folder sparse/0"
    # selected only by one of its segments `<folder>_<first frame>`: reading it is what selecting it means
    assert EndomapperDataset(root, {"sequences": ["case1_120"]}).skipped_folders() == [(root / "case1", why)]
    assert EndomapperDataset(root, {"sequences": ["case1"]}).skipped_folders() == [(root / "case1", why)]
    got = EndomapperDataset(root, {"sequences": ["case2_5", "case1_0"]}).skipped_folders()
    assert got == [(root / "case1", why), (root / "case2", why)]
    # neither a folder name nor `<folder>_<number>` of one: no folder is selected
    assert EndomapperDataset(root, {"sequences": ["case3_7", "case1_x"]}).skipped_folders() == []


def test_endomapper_segment_id_of_a_folder_name_needing_cleaning(tmp_path):
    root = tmp_path / "endomapper"
    (root / "case 1!").mkdir(parents=True)  # safe_id("case 1!", "40") == "case_1__40"
    got = EndomapperDataset(root, {"sequences": ["case_1__40"]}).skipped_folders()
    assert [p for p, _ in got] == [root / "case 1!"]
    assert EndomapperDataset(root, {"sequences": ["case_1_40"]}).skipped_folders() == []


def test_scared_reports_only_selected_dataset_folders(tmp_path):
    sc = tmp_path / "scared"
    _touch(sc / "dataset_1" / "keyframe_1" / "data" / "rgb.mp4")
    (sc / "dataset_1" / "keyframe_2").mkdir(parents=True)  # no video
    (sc / "dataset_2" / "keyframe_1").mkdir(parents=True)  # no video
    (sc / "dataset_3").mkdir()  # no keyframes
    (sc / "dataset_10").mkdir()  # no keyframes; its id part `dataset10` must not pass for `dataset1`
    no_kf = "no keyframe folders matching 'keyframe*'"

    def skipped(sequences):
        return [
            (p.relative_to(sc).as_posix(), why)
            for p, why in ScaredDataset(sc, {"sequences": sequences}).skipped_folders()
        ]

    got = skipped(["dataset1_keyframe1", "dataset1_keyframe2"])
    assert [p for p, _ in got] == ["dataset_1/keyframe_2"]
    assert got[0][1].startswith("no data/rgb.mp4")
    assert skipped(["dataset1_keyframe1"]) == []
    assert skipped(["dataset3_keyframe1"]) == [("dataset_3", no_kf)]
    assert [p for p, _ in skipped(["dataset2_keyframe1", "dataset10_keyframe4"])] == [
        "dataset_10",
        "dataset_2/keyframe_1",
    ]
    # no selection: everything lacking, sorted by path
    assert [p for p, _ in skipped([])] == ["dataset_1/keyframe_2", "dataset_10", "dataset_2/keyframe_1", "dataset_3"]


def test_endomapper_selection_by_unit_id_and_a_segment_look_alike(tmp_path):
    """`sequences` may name a folder by its unit id (`safe_id` of an unsafe name); an id naming one folder
    (`Seq_5`) that also reads as a segment of another (`Seq`) does not drag that other folder's failure in."""
    root = tmp_path / "endomapper"
    for name in ("Seq 001", "Seq", "Seq_5"):
        (root / name / "sparse" / "0").mkdir(parents=True)  # a model folder without a model: listed broken
    (seq,) = EndomapperDataset(root, {"sequences": ["Seq_001"]}).sequences()
    assert seq.id == "Seq_001"
    assert [s.id for s in EndomapperDataset(root, {"sequences": ["Seq_5"]}).sequences()] == ["Seq_5"]
    # a segment id of a broken folder still fails there rather than vanishing
    assert [s.id for s in EndomapperDataset(root, {"sequences": ["Seq_7"]}).sequences()] == ["Seq"]
