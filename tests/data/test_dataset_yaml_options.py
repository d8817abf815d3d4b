"""Each dataset yaml's `options:` comment names every field of its adapter's Options, and no other (the comment
is where a user looks for what can be set)."""

from __future__ import annotations

import dataclasses
import importlib
import re
from pathlib import Path

import pytest
from omegaconf import OmegaConf

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "datasets"
COMMENT = re.compile(r"#\s*(endo3r\.data\.\w+)\.Options:\s*(.*)$")


def _listed(text: str) -> list[str]:
    """The option names of a comment: identifiers before a parenthesis / colon note, comma-separated."""
    text = re.sub(r"\([^)]*\)", "", text)  # (default ...), (e.g. ...)
    return [m.group(0) for part in text.split(",") if (m := re.match(r"\s*\w+", part))]


@pytest.mark.parametrize("yaml", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.stem)
def test_options_comment_lists_the_adapters_fields(yaml):
    lines = yaml.read_text().splitlines()
    found = [(i, m) for i, line in enumerate(lines) if (m := COMMENT.search(line))]
    if not found:  # a second config of an adapter (scared_test): its first one carries the comment
        adapter = OmegaConf.load(yaml).source.adapter
        commented = [p for p in CONFIGS.glob("*.yaml") if f"endo3r.data.{adapter}.Options:" in p.read_text()]
        assert commented, f"{yaml.name}: no dataset yaml lists the options of adapter {adapter!r}"
        return
    ((i, m),) = found
    text, column = m.group(2), lines[i].index("#")
    for line in lines[i + 1 :]:  # a comment continued on the next lines, at the same column
        if not (line.startswith(" " * column + "#") and line[:column].strip() == ""):
            break
        text += " " + line[column + 1 :]
    fields = [f.name for f in dataclasses.fields(importlib.import_module(m.group(1)).Options)]
    assert sorted(s.strip() for s in _listed(text)) == sorted(fields), f"{yaml.name}: {text}"
