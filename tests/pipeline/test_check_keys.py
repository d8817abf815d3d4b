"""`check_keys`, the one check of a config layer that prepare and training both run: unknown keys and containers of
the wrong kind, at any depth, each message naming the layer, the key and the form it takes."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from pipeline.config import check_keys


@dataclass
class _Inner:
    ids: list[int] = field(default_factory=list)
    overrides: list[str] = field(default_factory=list)
    extra: dict[str, int] = field(default_factory=dict)


@dataclass
class _Outer:
    inner: _Inner = field(default_factory=_Inner)
    names: list[str] = field(default_factory=list)


def _message(data: dict, **kw) -> str:
    with pytest.raises(ValueError) as err:
        check_keys(data, _Outer, "layer.yaml", **kw)
    return str(err.value)


def test_a_nested_container_of_the_wrong_kind_is_named_by_its_dotted_key():
    assert _message({"inner": {"ids": {"a": 4, "b": 5}}}) == (
        "layer.yaml: config key inner.ids is a list, got a mapping (inner.ids.<name>=... or inner.ids={...}); "
        "give it as inner.ids=[4, 5] (in a YAML file: `ids: [4, 5]`)"
    )
    assert _message({"inner": {"extra": [1]}}) == (
        "layer.yaml: config key inner.extra is a mapping, got a list ([1]); give it as inner.extra.<name>=<value> "
        "(in a YAML file: `extra: {<name>: <value>}`)"
    )
    assert _message({"inner": [1, 2]}).endswith("; valid names: ['extra', 'ids', 'overrides']")


def test_key_value_lists_suggest_the_entries_as_one_shell_word():
    given = {"inner": {"overrides": {"a": {"b": 1}, "c:2": None}, "ids": {}}}
    assert "give it as inner.overrides=[a.b=1,c=2] (in a YAML file: `overrides: [a.b=1,c=2]`)" in _message(
        given, key_value_lists=True
    )
    # the same mapping for a list[str] key of a prepare config, a list of names: a string value is the name, else
    # its key; a number under a deeper key (`a.b: 1`) names nothing, so placeholders
    assert "give it as inner.overrides=[<value>, <value>]" in _message(given)
    assert "give it as names=[x]" in _message({"names": {"a": "x"}})
    assert "give it as names=[rectify, pack] (in a YAML file: `names: [rectify, pack]`)" in _message(
        {"names": {"rectify": 1, "pack": None}}
    )
    # a list of numbers has no names: its values, never the keys
    assert "give it as inner.ids=[4] (in a YAML file: `ids: [4]`)" in _message({"inner": {"ids": {"a": 4}}})
    assert "give it as names=[a=x]" in _message({"names": {"a": "x"}}, key_value_lists=True)
    assert "give it as inner.ids=[<value>,<value>]" in _message({"inner": {"ids": {"a": 4}}}, key_value_lists=True)


def test_an_unknown_key_is_found_first_in_layer_order_and_named_under_its_parent():
    assert _message({"inner": {"idz": 1}}) == (
        "layer.yaml.inner: unknown key 'idz' (did you mean 'ids'?); valid keys: ['extra', 'ids', 'overrides']"
    )
    assert _message({"zzz": 1}) == "layer.yaml: unknown key 'zzz'; valid keys: ['inner', 'names']"
    # one pass over the layer: the first bad key met is the one reported, whatever is wrong with it
    assert _message({"names": {"a": 1}, "nme": 1}).startswith("layer.yaml: config key names is a list")
    assert _message({"nme": 1, "names": {"a": 1}}).startswith("layer.yaml: unknown key 'nme'")


def test_a_well_formed_layer_passes():
    check_keys({"inner": {"ids": [1], "overrides": ["a=1"], "extra": {"a": 1}}, "names": []}, _Outer, "x")
    check_keys({"inner": {"ids": [1]}}, _Outer, "x", key_value_lists=True)
