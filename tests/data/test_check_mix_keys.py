"""check-data and the evaluation read a mix file as prepare does (`read_mix`): a misspelt key is refused there too,
not passed by the check and refused only by the prepare that follows it."""

import pytest

from endo3r.data.check import main
from endo3r.evaluation.rectified import mixes_listing


def _configs(tmp_path, mix_text: str):
    (tmp_path / "mixes").mkdir()
    (tmp_path / "mixes" / "m.yaml").write_text(mix_text)
    return tmp_path


def test_check_data_refuses_a_misspelt_entry_key(tmp_path):
    cfg = _configs(tmp_path, "datasets:\n  - {name: synthetic, wieght: 2}\n")
    with pytest.raises(ValueError, match=r"m\.yaml: datasets\[0\]: unknown key 'wieght' \(did you mean 'weight'\?\)"):
        main(["mix=m", f"configs_dir={cfg}"])


def test_check_data_refuses_a_misspelt_top_key(tmp_path):
    cfg = _configs(tmp_path, "datasets:\n  - {name: synthetic}\nparms: {}\n")
    with pytest.raises(ValueError, match=r"m\.yaml: unknown key 'parms' \(did you mean 'params'\?\)"):
        main(["mix=m", f"configs_dir={cfg}"])


def test_the_evaluations_mix_listing_reads_with_the_same_checks(tmp_path):
    cfg = _configs(tmp_path, "datasets:\n  - {name: scared, weight: -1}\n")
    with pytest.raises(ValueError, match=r"m\.yaml: datasets\[0\]\.weight \(scared\)"):
        mixes_listing("scared", cfg)
    (cfg / "mixes" / "m.yaml").write_text("datasets:\n  - {name: scared}\n  - {name: c3vd, weight: 0.5}\n")
    assert mixes_listing("c3vd", cfg) == ["m"] and mixes_listing("hamlyn", cfg) == []
