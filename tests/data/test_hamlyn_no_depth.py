"""A Hamlyn sequence without its depth folder is read without ground-truth depth, and says so: a warning per
sequence names the folder it looked for and the option that names it (`depth_dir: ''` asks for none, quietly)."""

from __future__ import annotations

import logging
import shutil

from endo3r.data import open_dataset
from endo3r.data.layouts import write_layout


def _root(tmp_path, clip, with_depth=(True, False)):
    for index, depth in enumerate(with_depth, 1):
        folder = write_layout(clip, "hamlyn", tmp_path, index=index)
        if not depth:
            shutil.rmtree(folder / "depth01")
    return tmp_path


def test_a_sequence_without_depth01_warns_naming_the_folder_and_the_option(tmp_path, clip_rect, caplog):
    root = _root(tmp_path, clip_rect)
    with caplog.at_level(logging.WARNING, logger="endo3r.data.hamlyn"):
        first, second = open_dataset("hamlyn", root, {})
    assert first.meta["has_depth"] and not second.meta["has_depth"]
    assert next(second.frames()).depth_gt is None and next(first.frames()).depth_gt is not None
    warned = [r.getMessage() for r in caplog.records if r.name == "endo3r.data.hamlyn"]
    assert len(warned) == 1, warned  # the sequence with its folder says nothing
    assert warned[0].startswith(f"{root / second.id / 'depth01'}: no such folder: sequence '{second.id}' has no")
    assert "source_options.depth_dir" in warned[0]


def test_depth_dir_empty_reads_no_depth_without_a_warning(tmp_path, clip_rect, caplog):
    root = _root(tmp_path, clip_rect, with_depth=(True, True))
    with caplog.at_level(logging.WARNING, logger="endo3r.data.hamlyn"):
        seqs = open_dataset("hamlyn", root, {"depth_dir": ""})
    assert [s.meta["has_depth"] for s in seqs] == [False, False]
    assert all(next(s.frames()).depth_gt is None for s in seqs)
    assert not [r for r in caplog.records if r.name == "endo3r.data.hamlyn"]
