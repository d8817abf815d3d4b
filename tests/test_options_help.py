"""`parse_options`: `--help` of every key=value command, and key errors that list the valid keys."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from endo3r.data.check import CheckOptions
from endo3r.evaluation.evaluate import EvalConfig
from endo3r.options import ReconstructorOptions, field_docs, options_help, parse_options


@dataclass
class Inner:
    """Nested settings."""

    depth: int = 2
    """How deep it goes."""


@dataclass
class Base:
    """A base schema."""

    alpha: float = 0.5
    """The first weight."""
    names: list[str] = field(default_factory=list)
    """Some names."""


@dataclass
class Child(Base):
    """A derived schema.

    More text that the help leaves out.
    """

    alpha: float = 0.25
    """The first weight, redefined."""
    inner: Inner = field(default_factory=Inner)
    """The nested part."""
    label: str = "???"
    """A mandatory label."""
    undocumented: bool = True


def test_field_docs_read_every_class_of_the_mro_subclasses_winning():
    assert field_docs(Child) == {
        "alpha": "The first weight, redefined.",
        "names": "Some names.",
        "inner": "The nested part.",
        "label": "A mandatory label.",
    }
    # multi-line docstrings come back dedented, whole
    assert field_docs(ReconstructorOptions)["model"].splitlines()[1].startswith("last.ckpt or its export")


def test_help_lists_every_field_in_order_with_type_default_and_doc_then_exits_0(capsys):
    with pytest.raises(SystemExit) as exit_:
        parse_options(Child, ["alpha=1", "--help"], "prog")
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == "usage: prog key=value ..."
    assert "A derived schema." in out and "More text" not in out
    expected = [
        "  alpha: float = 0.25",
        "      The first weight, redefined.",
        "  names: list[str] = []",
        "      Some names.",
        "  inner: Inner = (see below)",
        "      The nested part.",
        "  label: str = (required)",
        "      A mandatory label.",
        "  undocumented: bool = true",
    ]
    start = lines.index(expected[0])
    assert lines[start : start + len(expected)] == expected
    assert "  inner.depth: int = 2" in lines and "      How deep it goes." in lines
    assert out == options_help(Child, "prog") + "\n"  # what a command without parse_options can print


def test_help_of_a_command_schema_includes_the_inherited_options(capsys):
    with pytest.raises(SystemExit) as exit_:
        parse_options(EvalConfig, ["-h"], "endo3r.evaluation.evaluate")
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: endo3r.evaluation.evaluate key=value ...")
    ckpt = out.index("  ckpt: str | None = null\n      Checkpoint (DUSt3R / MonST3R / Spann3R / Endo3R)")
    dataset = out.index("  dataset: str = (required)\n      Dataset id: configs/datasets/<id>.yaml.")
    assert ckpt < dataset  # inherited fields first, in declaration order
    assert out.count("\n  ckpt:") == 1


def test_unknown_key_lists_the_valid_keys_and_the_closest():
    with pytest.raises(ValueError) as err:
        parse_options(CheckOptions, ["framez=all"], "endo3r.data.check")
    msg = str(err.value)
    assert msg == (
        "endo3r.data.check: unknown key 'framez' (did you mean 'frames'?); valid keys: "
        "['configs_dir', 'dataset', 'datasets', 'frames', 'mix', 'root'] (see endo3r.data.check --help)"
    )
    with pytest.raises(ValueError, match=r"^prog: unknown key 'zzz'; valid keys: \['alpha', 'inner', 'label', 'names'"):
        parse_options(Child, ["zzz=1"], "prog")
    with pytest.raises(
        ValueError, match=r"^prog\.inner: unknown key 'dept' \(did you mean 'depth'\?\); valid keys: \['depth'\] \(see"
    ):
        parse_options(Child, ["label=x", "inner.dept=3"], "prog")


def test_other_argument_errors_name_the_argument():
    # the one key=value check (pipeline.config.parse_overrides), pointing at this command's --help
    with pytest.raises(ValueError, match=r"^prog: override 'clip.mp4' must look like key=value \(see prog --help\)$"):
        parse_options(Child, ["clip.mp4"], "prog")
    with pytest.raises(ValueError, match=r"^prog: override '=1' must look like key=value \(see prog --help\)$"):
        parse_options(Child, ["label=x", "=1"], "prog")
    with pytest.raises(ValueError, match=r"^prog: config key names is a list, got a mapping .*give it as names=\[a\]"):
        parse_options(Child, ["label=x", "names.first=a"], "prog")
    with pytest.raises(ValueError, match="prog: .*label"):  # the mandatory field left unset
        parse_options(Child, [], "prog")


def test_a_list_for_a_mapping_option_names_the_key():
    """omegaconf's own merge error ("Cannot merge incompatible container types") names neither key nor form."""
    with pytest.raises(
        ValueError,
        match=r"^endo3r\.reconstruct: config key policy_params is a mapping, got a list \(\[1, 2\]\); give it as "
        r"policy_params\.<name>=<value> .*\(see endo3r\.reconstruct --help\)$",
    ):
        parse_options(ReconstructorOptions, ["policy_params=[1,2]"], "endo3r.reconstruct")
    with pytest.raises(
        ValueError, match=r"^prog: config key inner is a mapping, got a list .*valid names: \['depth'\]"
    ):
        parse_options(Child, ["label=x", "inner=[3]"], "prog")


def test_values_parse_into_the_schema_nested_ones_too():
    got = parse_options(Child, ["label=x", "names=[a,b]", "inner.depth=5", "alpha=2"], "prog")
    assert got == Child(alpha=2.0, names=["a", "b"], inner=Inner(depth=5), label="x")
    assert isinstance(got.inner, Inner)
