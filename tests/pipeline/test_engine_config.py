"""Config composition: precedence of the layers, typed validation, misspelt keys listing the valid ones."""

from __future__ import annotations

import engine_toy
import pytest

from pipeline.config import compose


@pytest.fixture
def cfg_dir(tmp_path):
    raw = engine_toy.write_raw(tmp_path / "raw")
    return engine_toy.write_configs(tmp_path / "configs", raw, tmp_path / "cache")


def _scale(cfg_dir, *overrides):
    return compose(cfg_dir, list(overrides)).datasets["alpha"].params["count"].scale


def test_composes_typed_instances_in_topological_order(cfg_dir, tmp_path):
    (cfg_dir / "datasets" / "alpha.yaml").write_text(
        f"name: alpha\nsource: {{root: {tmp_path / 'raw'}}}\nstages: [double, count]\n"
    )
    cfg = compose(cfg_dir, ["workers=3", "stages.count.runtime.batch_size=8"])
    ds = cfg.datasets["alpha"]
    assert ds.stages == ["count", "double"] and ds.weight == 1.0
    assert isinstance(ds.params["count"], engine_toy.CountParams) and ds.params["double"].factor == 2
    assert isinstance(cfg.runtime["count"], engine_toy.ToyRuntime) and cfg.runtime["count"].batch_size == 8
    assert cfg.workers == 3 and cfg.cache_root == (tmp_path / "cache").resolve() and cfg.mix == "toy"
    assert ds.source == {"root": str(tmp_path / "raw")}


def test_param_precedence_stage_dataset_mix_cli(cfg_dir, tmp_path):
    (cfg_dir / "stages" / "count.yaml").write_text("params: {scale: 2}\n")
    assert _scale(cfg_dir) == 2
    (cfg_dir / "datasets" / "alpha.yaml").write_text(
        f"name: alpha\nsource: {{root: {tmp_path / 'raw'}}}\nstages: [count]\nparams: {{count: {{scale: 3}}}}\n"
    )
    assert _scale(cfg_dir) == 3
    (cfg_dir / "mixes" / "toy.yaml").write_text("datasets: [{name: alpha, weight: 2}]\nparams: {count: {scale: 4}}\n")
    assert _scale(cfg_dir) == 4
    assert _scale(cfg_dir, "stages.count.params.scale=5") == 5
    assert compose(cfg_dir, []).datasets["alpha"].params["count"].tag == "a"  # untouched fields keep defaults


def test_dataset_source_override(cfg_dir, tmp_path):
    cfg = compose(cfg_dir, [f"datasets.alpha.source.root={tmp_path / 'x'}"])
    assert cfg.datasets["alpha"].source["root"] == str(tmp_path / "x")


@pytest.mark.parametrize(
    "override, match",
    [
        (
            "stages.count.params.scael=2",
            r"command line: stages.count.params: unknown key 'scael' \(did you mean 'scale'\?\); valid keys: "
            r"\['scale', 'tag'\]",
        ),
        (
            "stages.count.runtime.batchsize=2",
            r"unknown key 'batchsize' \(did you mean 'batch_size'\?\); valid keys: \['batch_size', 'calls_dir'",
        ),
        ("stages.count.parms.scale=2", r"unknown key 'parms' \(did you mean 'params'\?\); valid keys: \['params'"),
        ("wrkers=2", r"unknown key 'wrkers' \(did you mean 'workers'\?\); valid keys: \['cache_root', 'datasets'"),
        ("stages.cont.params.scale=2", r"stages.cont: unknown stage; valid stages: \['count', 'double', 'weighted'\]"),
        ("datasets.beta.source.root=/x", r"datasets.beta: not in mix 'toy'; its datasets: \['alpha'\]"),
        ("stages.count.params.scale=abc", r"command line: stages.count.params: ValidationError"),
        ("mix=nope", r"mixes/nope.yaml does not exist; available: \['toy'\]"),
        ("justaword", r"must look like key=value"),
    ],
)
def test_bad_overrides_fail_clearly(cfg_dir, override, match):
    with pytest.raises(ValueError, match=match):
        compose(cfg_dir, [override])


def test_misspelt_keys_in_files_name_the_file(cfg_dir, tmp_path):
    (cfg_dir / "stages" / "count.yaml").write_text("params: {scal: 2}\n")
    with pytest.raises(
        ValueError, match=r"count.yaml: params: unknown key 'scal' \(did you mean 'scale'\?\); valid keys: \['scale'"
    ):
        compose(cfg_dir, [])
    (cfg_dir / "stages" / "count.yaml").write_text("parameters: {scale: 2}\n")
    with pytest.raises(
        ValueError, match=r"count.yaml: unknown key 'parameters' \(did you mean 'params'\?\); valid keys"
    ):
        compose(cfg_dir, [])
    (cfg_dir / "stages" / "count.yaml").unlink()
    (cfg_dir / "datasets" / "alpha.yaml").write_text(f"name: alpha\nsource: {{root: {tmp_path}}}\nstagse: [count]\n")
    valid = r"valid keys: \['exclude', 'name', 'params', 'source'"
    with pytest.raises(ValueError, match=r"alpha.yaml: unknown key 'stagse' \(did you mean 'stages'\?\); " + valid):
        compose(cfg_dir, [])
    (cfg_dir / "prepare.yaml").write_text("registry: engine_toy\nmixx: toy\n")
    with pytest.raises(ValueError, match=r"prepare.yaml: unknown key 'mixx' \(did you mean 'mix'\?\); valid keys"):
        compose(cfg_dir, [])


def test_stage_graph_errors(cfg_dir, tmp_path):
    ds = cfg_dir / "datasets" / "alpha.yaml"
    ds.write_text(f"name: alpha\nsource: {{root: {tmp_path}}}\nstages: [count, flow]\n")
    with pytest.raises(ValueError, match=r"unknown stage 'flow'; valid stages: \['count', 'double', 'weighted'\]"):
        compose(cfg_dir, [])
    ds.write_text(f"name: alpha\nsource: {{root: {tmp_path}}}\nstages: [double]\n")
    with pytest.raises(ValueError, match=r"stage 'double' reads 'count', which is not in this dataset's stages"):
        compose(cfg_dir, [])
    ds.write_text(f"name: alpha\nsource: {{root: {tmp_path}}}\nstages: [count]\nparams: {{double: {{factor: 1}}}}\n")
    with pytest.raises(ValueError, match=r"params: unknown stage 'double'; this dataset's stages: \['count'\]"):
        compose(cfg_dir, [])
    ds.write_text(f"name: beta\nsource: {{root: {tmp_path}}}\nstages: [count]\n")
    with pytest.raises(ValueError, match=r"name is 'beta', expected 'alpha'"):
        compose(cfg_dir, [])
