"""evaluate's dataset= and the raw folder it resolves are named as the data check names them: a misspelt id gets
the closest one (`dataset=hamlin` listed the ids without a suggestion), a raw root that is a file is said to be one
(it was said not to exist)."""

from __future__ import annotations

import pytest

from endo3r.data.schema import DataError
from endo3r.evaluation.evaluate import open_eval_dataset, read_dataset_yaml


def test_a_misspelt_dataset_gets_the_closest_id():
    with pytest.raises(ValueError, match=r"dataset='hamlin': no .*hamlin\.yaml \(did you mean 'hamlyn'\?\)"):
        read_dataset_yaml("hamlin")


def test_a_raw_root_that_is_a_file_is_named_as_one(tmp_path, monkeypatch):
    (tmp_path / "hamlyn").write_text("not a folder")
    monkeypatch.setenv("ENDO3R_RAW", str(tmp_path))
    with pytest.raises(DataError, match=r"hamlyn: the raw folder of dataset hamlyn is a file, expected a folder"):
        open_eval_dataset("hamlyn")
    (tmp_path / "hamlyn").unlink()
    with pytest.raises(DataError, match=r"hamlyn: the raw folder of dataset hamlyn does not exist"):
        open_eval_dataset("hamlyn")
