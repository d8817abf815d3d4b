"""A mapping given to a list key of the prepare configs (or a list to a mapping key) is one error naming the layer,
the key and the form it takes, not omegaconf's bare "Cannot merge incompatible container types" TypeError.

Composed from the repository's configs (optical_flow's `strides` and a dataset's `stages` / `exclude` are lists)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.config import compose

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (
            "stages.optical_flow.params.strides.a=2",
            "command line: stages.optical_flow.params: config key strides is a list, got a mapping "
            "(strides.<name>=... or strides={...}); give it as strides=[2] (in a YAML file: `strides: [2]`)",
        ),
        (
            "stages.optical_flow.params.strides={a: 1, b: 3}",
            "command line: stages.optical_flow.params: config key strides is a list, got a mapping "
            "(strides.<name>=... or strides={...}); give it as strides=[1, 3] (in a YAML file: `strides: [1, 3]`)",
        ),
        (
            "datasets.synthetic.exclude.a=seq_0",
            "command line: datasets.synthetic: config key exclude is a list, got a mapping (exclude.<name>=... or "
            "exclude={...}); give it as exclude=[seq_0] (in a YAML file: `exclude: [seq_0]`)",
        ),
        (
            "datasets.synthetic.stages={a: {b: null}}",  # no value to show: a placeholder list
            "command line: datasets.synthetic: config key stages is a list, got a mapping (stages.<name>=... or "
            "stages={...}); give it as stages=[<value>, <value>] (in a YAML file: `stages: [<value>, <value>]`)",
        ),
        # and the other way round: a list for a mapping key
        (
            "datasets.synthetic.source=[1]",
            "command line: datasets.synthetic: config key source is a mapping, got a list ([1]); give it as "
            "source.<name>=<value> (in a YAML file: `source: {<name>: <value>}`)",
        ),
        (
            "stages.optical_flow.params=[1]",
            "command line: stages.optical_flow: config key params is a mapping, got a list ([1]); give it as "
            "params.<name>=<value> (in a YAML file: `params: {<name>: <value>}`)",
        ),
        (
            "stages.optical_flow.params.raft=[1, 2]",
            "command line: stages.optical_flow.params: config key raft is a mapping, got a list ([1, 2]); give it as "
            "raft.<name>=<value> (in a YAML file: `raft: {<name>: <value>}`); valid names: "
            "['fb_alpha', 'fb_beta', 'model', 'num_flow_updates', 'weights']",
        ),
    ],
)
def test_a_mapping_for_a_list_key_on_the_command_line_names_the_key_and_the_form_it_takes(override, message):
    with pytest.raises(ValueError) as err:
        compose(CONFIGS, [override])
    assert str(err.value) == message


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{path} no longer holds {old!r}: update this test"
    path.write_text(text.replace(old, new))


def test_a_mapping_for_a_list_key_in_a_yaml_file_names_the_file(tmp_path):
    configs = tmp_path / "configs"
    shutil.copytree(CONFIGS, configs)
    mix = configs / "mixes" / "synthetic.yaml"
    _edit(mix, "    stride: 1 ", "    stride: 1\n  optical_flow:\n    strides: {a: 1}\n")
    with pytest.raises(ValueError, match=rf"^{mix}: params.optical_flow: config key strides is a list, got a mapping"):
        compose(configs, [])
    shutil.copy(CONFIGS / "mixes" / "synthetic.yaml", mix)
    dataset = configs / "datasets" / "synthetic.yaml"
    _edit(dataset, "stages: [rectify, stereo_depth, optical_flow, video_depth, pack]", "stages: {rectify: 1}")
    # a list of stage names: the mapping's keys are the names (a list of numbers, like `strides`, keeps the values)
    with pytest.raises(
        ValueError, match=rf"^{dataset}: config key stages is a list, got a mapping.*stages=\[rectify\]"
    ):
        compose(configs, [])
    shutil.copy(CONFIGS / "datasets" / "synthetic.yaml", dataset)
    stage = configs / "stages" / "optical_flow.yaml"
    _edit(stage, "  strides: [1] ", "  strides: {x: 1} ")
    with pytest.raises(ValueError, match=rf"^{stage}: params: config key strides is a list, got a mapping"):
        compose(configs, [])


def test_lists_and_mappings_given_as_such_still_compose():
    cfg = compose(CONFIGS, ["stages.optical_flow.params.strides=[1, 2]", "datasets.synthetic.exclude=[seq_9]"])
    ds = cfg.datasets["synthetic"]
    assert ds.params["optical_flow"].strides == [1, 2] and ds.exclude == ["seq_9"]
    assert (
        compose(CONFIGS, ["stages.optical_flow.params.raft.num_flow_updates=3"])
        .datasets["synthetic"]
        .params["optical_flow"]
        .raft.num_flow_updates
        == 3
    )


@dataclass
class _Optional:
    """Fields whose container is one member of a `X | None` union."""

    ids: list[int] | None = None
    extra: dict[str, int] | None = None


def test_optional_lists_and_mappings_are_checked_too():
    from pipeline.config import build_typed

    with pytest.raises(ValueError, match=r"^prepare.yaml: config key ids is a list, got a mapping .* ids=\[4\]"):
        build_typed(_Optional, [("prepare.yaml", {"ids": {"a": 4}})])
    with pytest.raises(ValueError, match=r"^prepare.yaml: config key extra is a mapping, got a list \(\[1, 2\]\)"):
        build_typed(_Optional, [("prepare.yaml", {"extra": [1, 2]})])
    assert build_typed(_Optional, [("prepare.yaml", {"ids": [4], "extra": {"a": 1}})]) == _Optional([4], {"a": 1})
