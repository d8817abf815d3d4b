"""`key=value` overrides: parsed as OmegaConf reads them, and a value YAML refuses names its override."""

from __future__ import annotations

import pytest

from endo3r.options import parse_options
from endo3r.reconstruct import ReconstructConfig
from pipeline.config import parse_overrides


def test_overrides_nest_and_keep_yaml_types():
    got = parse_overrides(["mix=synthetic", "stages.rectify.params.width=320", "a.b=[1, 2]", 'g="**/*.npz"'])
    assert got == {"mix": "synthetic", "stages": {"rectify": {"params": {"width": 320}}}, "a": {"b": [1, 2]},
                   "g": "**/*.npz"}  # fmt: skip


@pytest.mark.parametrize("bad", ["datasets.x.source.options.glob=**/*.npz", "out=*a", "k=[1, 2"])
def test_a_value_yaml_refuses_names_its_override_and_the_quoting(bad):
    key, value = bad.split("=", 1)
    with pytest.raises(ValueError) as err:
        parse_overrides(["mix=synthetic", bad, "workers=2"], "prepare")
    msg = str(err.value)
    assert msg.startswith(f"prepare: override {bad!r}: the value is not valid YAML")
    assert msg.endswith(f"""quote it, e.g. {key}='"{value}"'""") and "\n" not in msg
    # the suggested quoting is what a shell passes on: the value arrives as a string
    quoted = parse_overrides([f'{key}="{value}"'])
    node = quoted
    for part in key.split("."):
        node = node[part]
    assert node == value


def test_not_key_value_is_refused():
    with pytest.raises(ValueError, match="override 'mix' must look like key=value"):
        parse_overrides(["mix"])


def test_command_schemas_report_the_same_way():
    with pytest.raises(ValueError, match=r"^endo3r.reconstruct: override 'out=\*a': the value is not valid YAML"):
        parse_options(ReconstructConfig, ["input=x.mp4", "out=*a"], "endo3r.reconstruct")


def test_model_config_overrides_report_the_same_way():
    from endo3r.model.config import load_model_config

    with pytest.raises(ValueError, match=r"tiny.yaml: override 'dec_depth=\*x': the value is not valid YAML"):
        load_model_config("tiny", ["dec_depth=*x"])
    assert load_model_config("tiny", ["dec_depth=2"]).dec_depth == 2
