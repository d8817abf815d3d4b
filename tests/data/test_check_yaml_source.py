"""`endo3r.data.check._yaml_source_with`: the `source:` of a dataset yaml no mix lists, with its
`datasets.<id>.source.*` overrides. Its messages for a missing yaml, a source that does not resolve, and an
override that does not apply; and the yaml is read once (it was read a second time for the merge)."""

from __future__ import annotations

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from endo3r.data.check import _yaml_source_with


@pytest.fixture
def configs(tmp_path):
    datasets = tmp_path / "datasets"
    datasets.mkdir()
    (datasets / "lab.yaml").write_text("source:\n  adapter: hamlyn\n  root: /data/lab\n  options: {baseline_mm: 4}\n")
    (datasets / "lost.yaml").write_text("source:\n  adapter: hamlyn\n  root: ${oc.env:ENDO3R_TEST_UNSET_VAR}\n")
    return tmp_path


def test_the_overrides_apply_over_the_yaml_source(configs):
    got = _yaml_source_with("lab", configs, ["datasets.lab.source.options.baseline_mm=5", "datasets.other.x=1"])
    assert got == {"adapter": "hamlyn", "root": "/data/lab", "options": {"baseline_mm": 5}}


def test_the_yaml_is_read_once(configs, monkeypatch):
    reads: list[Path] = []
    load = OmegaConf.load
    monkeypatch.setattr(OmegaConf, "load", lambda p: reads.append(Path(p)) or load(p))
    _yaml_source_with("lab", configs, ["datasets.lab.source.options.baseline_mm=5"])
    assert reads == [configs / "datasets" / "lab.yaml"]


def test_a_missing_yaml_names_the_closest_dataset(configs):
    with pytest.raises(ValueError, match=r"dataset='labb': no .*labb\.yaml \(did you mean 'lab'\?\); known datasets"):
        _yaml_source_with("labb", configs, [])


def test_a_source_that_does_not_resolve_names_the_yaml(configs, monkeypatch):
    monkeypatch.delenv("ENDO3R_TEST_UNSET_VAR", raising=False)
    with pytest.raises(ValueError, match=r"lost\.yaml: expected source\.root and source\.options \("):
        _yaml_source_with("lost", configs, [])


def test_an_override_that_does_not_resolve_names_itself_and_the_yaml(configs, monkeypatch):
    monkeypatch.delenv("ENDO3R_TEST_UNSET_VAR", raising=False)
    bad = "datasets.lab.source.options.left_dir=${oc.env:ENDO3R_TEST_UNSET_VAR}"
    with pytest.raises(
        ValueError,
        match=r"endo3r\.data\.check: datasets\.lab\.source\.options\.left_dir=.*: not valid "
        r"for .*lab\.yaml \(",
    ):
        _yaml_source_with("lab", configs, [bad])
