"""An escaped `\\${...}` in a config layer is a literal string after `compose`: kept as written (less the escape),
never resolved by a later merge, and its `oc.env` read neither made nor recorded; real reads still are."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf
from test_engine_run import Toy

from pipeline.config import _literal, compose

ESCAPED = "\\${oc.env:TOY_ESC}"  # as written in the yaml / on the command line
LITERAL = "${oc.env:TOY_ESC}"  # what the user wants to get back


def _toy(tmp_path, monkeypatch) -> Toy:
    """A toy whose dataset yaml holds a real `${oc.env:TOY_RAW}` read and two escaped ones."""
    toy = Toy(tmp_path)
    monkeypatch.setenv("TOY_RAW", str(toy.raw.parent))
    (toy.cfg_dir / "datasets" / "alpha.yaml").write_text(
        f"name: alpha\nsource: {{root: '${{oc.env:TOY_RAW}}/{toy.raw.name}', note: '{ESCAPED}'}}\n"
        f"stages: [count, double]\nparams: {{count: {{tag: 'x-{ESCAPED}'}}}}\n"
    )
    return toy


@pytest.mark.parametrize("value", [None, "set-but-unwanted"])
def test_an_escaped_env_interpolation_in_a_dataset_yaml_stays_literal(tmp_path, monkeypatch, value):
    toy = _toy(tmp_path, monkeypatch)
    if value is None:
        monkeypatch.delenv("TOY_ESC", raising=False)  # the old code failed here: variable not found
    else:
        monkeypatch.setenv("TOY_ESC", value)
    cfg = compose(toy.cfg_dir)
    alpha = cfg.datasets["alpha"]
    assert alpha.source == {"root": str(toy.raw), "note": LITERAL}
    assert alpha.params["count"].tag == f"x-{LITERAL}"  # through two merges (DatasetFile, then CountParams)
    assert cfg.env_read == {"TOY_RAW": str(toy.raw.parent)}  # the real read only


def test_an_escaped_interpolation_on_the_command_line_stays_literal(tmp_path, monkeypatch):
    toy = _toy(tmp_path, monkeypatch)
    monkeypatch.setenv("TOY_ESC", "unwanted")
    monkeypatch.setenv("TOY_TAG", "t")
    cfg = compose(toy.cfg_dir, [f"stages.count.params.tag={ESCAPED}-${{oc.env:TOY_TAG}}"])
    assert cfg.datasets["alpha"].params["count"].tag == f"{LITERAL}-t"
    assert cfg.env_read == {"TOY_RAW": str(toy.raw.parent), "TOY_TAG": "t"}


TEXTS = ["${x}", "\\${x}", "\\\\${x}", "a${x}b${y", "${x", "a\\b", "a\\\\b\\", "$x", "plain", "${oc.env:X,${y}}"]


@pytest.mark.parametrize("text", TEXTS)
def test_literal_strings_come_back_from_omegaconf_unchanged(text):
    given = {"x": "X", "y": "Y", "v": text, "nested": [{"w": text}, 3]}
    back = OmegaConf.to_container(OmegaConf.create(_literal(given)), resolve=True)
    assert back == given
