"""A mapping given to a list key of the training config (`model_overrides.enc_depth=1`,
`model_overrides={enc_depth: 1}`, the same in a recipe file) fails naming the key and the list form to write;
before, omegaconf's merge raised a bare "Cannot merge incompatible container types" TypeError."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from endo3r.training.train import compose, main

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("given", "key", "expected"),
    [
        ("model_overrides.enc_depth=1", "model_overrides", "model_overrides=[enc_depth=1]"),
        (
            "model_overrides={enc_depth: 1, dec_depth: 2}",
            "model_overrides",
            "model_overrides=[enc_depth=1,dec_depth=2]",
        ),
        ("model_overrides={enc_depth:1}", "model_overrides", "model_overrides=[enc_depth=1]"),  # YAML: key, no value
        (
            "data.prepare_overrides.stages.rectify.params.width=80",
            "data.prepare_overrides",
            "data.prepare_overrides=[stages.rectify.params.width=80]",
        ),
        ("optim.betas.first=0.9", "optim.betas", "optim.betas=[<value>,<value>]"),
    ],
)
def test_a_mapping_for_a_list_key_names_the_key_and_the_list_to_write(given, key, expected):
    with pytest.raises(ValueError) as err:
        compose([given])
    message = str(err.value)
    assert message.startswith(f"command line: config key {key} is a list, got a mapping")
    assert f"give it as {expected}" in message


def test_the_list_form_still_works_and_a_recipe_file_is_named(tmp_path):
    assert compose(["model_overrides=[enc_depth=1,dec_depth=1]"]).model_overrides == ["enc_depth=1", "dec_depth=1"]
    train_dir = tmp_path / "train"
    train_dir.mkdir()
    shutil.copy(REPO / "configs" / "train" / "default.yaml", train_dir / "default.yaml")
    (train_dir / "deep.yaml").write_text("model_overrides:\n  enc_depth: 3\n")
    with pytest.raises(ValueError, match=r"deep\.yaml: config key model_overrides is a list.*`model_overrides: "
                       r"\[enc_depth=3\]`"):  # fmt: skip
        compose(["exp=deep"], train_dir)


def test_the_command_line_prints_it_as_an_input_error(capsys):
    assert main(["model_overrides.enc_depth=1"]) == 2
    assert "error: command line: config key model_overrides is a list" in capsys.readouterr().err


def test_a_list_for_a_section_names_the_section_and_its_keys():
    # before, omegaconf's "Merge error: list is not a subclass of OptimConfig", naming neither the key nor its form
    with pytest.raises(ValueError) as err:
        compose(["optim=[1]"])
    message = str(err.value)
    assert message.startswith(
        "command line: config key optim is a mapping, got a list ([1]); give it as optim.<name>=<value> "
        "(in a YAML file: `optim: {<name>: <value>}`); valid names: ["
    )
    assert "'betas'" in message and "'lr'" in message
