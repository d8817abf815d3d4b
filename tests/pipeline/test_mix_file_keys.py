"""A mix file holds `datasets: [{name, weight}]` and `params:` only: a misspelt key or a weight that is not a finite
number >= 0 is refused naming the file and the key, and every shipped mix passes."""

from __future__ import annotations

from pathlib import Path

import engine_toy
import pytest

from pipeline.config import compose

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def cfg_dir(tmp_path):
    raw = engine_toy.write_raw(tmp_path / "raw")
    return engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache")


def _write_mix(cfg_dir: Path, text: str) -> None:
    (cfg_dir / "mixes" / "toy.yaml").write_text(text)


@pytest.mark.parametrize(
    "text, match",
    [
        (
            "datasets: [{name: alpha, wieght: 0.0}]\n",
            r"toy\.yaml: datasets\[0\]: unknown key 'wieght' \(did you mean 'weight'\?\); valid keys: "
            r"\['name', 'weight'\]$",
        ),
        (
            "datasets: [{nmae: alpha}]\n",
            r"toy\.yaml: datasets\[0\]: unknown key 'nmae' \(did you mean 'name'\?\)",
        ),
        (
            "datasets: [{name: alpha}]\nparms: {count: {scale: 4}}\n",
            r"toy\.yaml: unknown key 'parms' \(did you mean 'params'\?\); valid keys: \['datasets', 'params'\]$",
        ),
        ("datasets: [{name: alpha}]\nepochs: 3\n", r"toy\.yaml: unknown key 'epochs'; valid keys"),
        ("dataset: [{name: alpha}]\n", r"toy\.yaml: unknown key 'dataset' \(did you mean 'datasets'\?\)"),
    ],
)
def test_misspelt_mix_keys_name_the_file_and_the_closest_key(cfg_dir, text, match):
    _write_mix(cfg_dir, text)
    with pytest.raises(ValueError, match=match):
        compose(cfg_dir, [])


@pytest.mark.parametrize("weight, shown", [("abc", "'abc'"), ("-0.5", "-0.5"), (".nan", "nan"), (".inf", "inf"),
                                           ("true", "True"), ("null", "None"), ("[1]", r"\[1\]")])  # fmt: skip
def test_a_weight_that_is_not_a_finite_number_at_least_zero_is_refused(cfg_dir, weight, shown):
    _write_mix(cfg_dir, f"datasets: [{{name: alpha, weight: {weight}}}]\n")
    with pytest.raises(ValueError, match=rf"toy\.yaml: datasets\[0\]\.weight \(alpha\): expected a finite number >= 0 "
                       rf".* got {shown}$"):  # fmt: skip
        compose(cfg_dir, [])


def test_valid_weights_read_as_floats(cfg_dir, monkeypatch):
    _write_mix(cfg_dir, "datasets: [{name: alpha, weight: 0}]\n")
    assert compose(cfg_dir, []).datasets["alpha"].weight == 0.0
    _write_mix(cfg_dir, "datasets: [{name: alpha, weight: 2}]\n")
    assert compose(cfg_dir, []).datasets["alpha"].weight == 2.0
    monkeypatch.setenv("ALPHA_WEIGHT", "0.25")  # an interpolated weight arrives as a string
    _write_mix(cfg_dir, "datasets: [{name: alpha, weight: '${oc.env:ALPHA_WEIGHT}'}]\n")
    assert compose(cfg_dir, []).datasets["alpha"].weight == 0.25


@pytest.mark.parametrize("mix", sorted(p.stem for p in (REPO / "configs" / "mixes").glob("*.yaml")))
def test_every_shipped_mix_composes(mix):
    cfg = compose(REPO / "configs", [f"mix={mix}"])
    assert cfg.datasets and all(ds.weight >= 0 for ds in cfg.datasets.values())
