"""A mapping given to a list option of a key=value command (reconstruct / eval / demo, `parse_options`) is refused
with the form that works on its command line: `export.colmap=1` used to be told `give it as export=[1] (in a YAML
file: `export: [1]`)`, a value that is no format, in a file these commands do not read."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from endo3r.options import parse_options


@dataclass
class _Options:
    export: list[str] = field(default_factory=list)
    intrinsics: list[float] | None = None
    pnp: dict = field(default_factory=dict)


def _message(*argv: str) -> str:
    with pytest.raises(ValueError) as err:
        parse_options(_Options, list(argv), "endo3r.fake")
    return str(err.value)


@pytest.mark.parametrize(
    ("argv", "form"),
    [
        (["export.colmap=1"], "export=[colmap]"),  # a flag-like value: the key is the item meant
        (["export={colmap: true, nerfstudio: true}"], "export=[colmap,nerfstudio]"),  # one shell word
        (["export={colmap}"], "export=[colmap]"),  # YAML's set-like form: keys without values
        (["export.first=colmap"], "export=[colmap]"),  # a string value is the item
        (["intrinsics.fx=500", "intrinsics.fy=510"], "intrinsics=[500,510]"),  # numbers: the values
    ],
)
def test_a_mapping_for_a_list_option_suggests_a_list_for_the_command_line(argv, form):
    key = form.split("=")[0]
    assert _message(*argv) == (
        f"endo3r.fake: config key {key} is a list, got a mapping ({key}.<name>=... or {key}={{...}}); give it as "
        f"{form} (see endo3r.fake --help)"
    )


def test_a_list_for_a_mapping_option_names_no_yaml_file():
    assert _message("pnp=[1]") == (
        "endo3r.fake: config key pnp is a mapping, got a list ([1]); give it as pnp.<name>=<value> "
        "(see endo3r.fake --help)"
    )
