"""Start-up warning for a mix dataset that no enabled loss term can train, and the error when none can.

`synthetic_b` is repacked here with flow supervision only (its yaml switches conf, depth and metric off, as a
GT-free video dataset without pseudo-depth would have them), from the session's upstream stage outputs, so only its
`pack` stage runs.
"""

from __future__ import annotations

import copy
import logging
import shutil
from types import SimpleNamespace

import pytest
import yaml
from _train_shards import STAGE_OVERRIDES, tiny_overrides

from endo3r.training.data import PackSupervision, check_trainable, find_pack_sources
from endo3r.training.train import compose, enabled_terms, main, run

NO_FLOW = "loss.weights={flow: 0.0, depth: 1.0, conf: 1.0}"


@pytest.fixture(scope="module")
def flow_only(shards, tmp_path_factory):
    """The session's configs with synthetic_b packed with flow supervision only, and a mix `b_only` of it alone."""
    from pipeline import RunOptions, prepare
    from pipeline import compose as prepare_compose

    configs = tmp_path_factory.mktemp("untrainable") / "configs"
    shutil.copytree(shards.configs, configs)
    path = configs / "datasets" / "synthetic_b.yaml"
    ds = yaml.safe_load(path.read_text())
    ds["params"]["pack"] = {"supervision": {"conf": False, "depth": False, "metric": False}}
    path.write_text(yaml.safe_dump(ds))
    (configs / "mixes" / "b_only.yaml").write_text(yaml.safe_dump({"datasets": [{"name": "synthetic_b", "weight": 1}]}))
    result = prepare(
        prepare_compose(configs, ["mix=two", f"cache_root={shards.cache}", *STAGE_OVERRIDES]), RunOptions()
    )
    assert result.ok, [(o.stage, o.state, o.failed) for o in result.outcomes]
    return configs


def untrainable_warnings(caplog) -> list[str]:
    return [
        r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "trains nothing" in r.getMessage()
    ]


def test_the_flags_are_those_of_the_pack_manifest(shards, flow_only):
    a, b = find_pack_sources(flow_only, "two", str(shards.cache), STAGE_OVERRIDES, 1)
    assert (a.name, b.name) == ("synthetic", "synthetic_b")
    assert a.supervision.flags == {"conf": True, "flow": True, "depth": True, "metric": True}
    assert b.supervision.flags == {"conf": False, "flow": True, "depth": False, "metric": False}
    assert b.supervision.allowed == {"conf": False, "flow": True, "depth": False, "metric": False}
    assert b.supervision.depth_sources == ("gt",) and b.supervision.video_depth == "stereo"


def test_a_dataset_no_enabled_term_trains_is_warned_about_before_the_run_starts(shards, flow_only, tmp_path, caplog):
    run_dir = tmp_path / "run"
    overrides = tiny_overrides(shards, run_dir, "mix=two", f"configs_dir={flow_only}", "trainer.max_steps=1", NO_FLOW)
    with caplog.at_level(logging.INFO):
        run(compose(overrides))
    (text,) = untrainable_warnings(caplog)
    assert text.startswith("dataset synthetic_b (mix weight 0.25, 25% of the clips drawn) trains nothing")
    assert "(loss.weights.depth=1, loss.weights.conf=1)" in text
    assert "its training clips carry only flow supervision" in text
    assert "enable loss.weights.flow (its clips have flow labels)" in text
    assert "into both make prepare-data's overrides and data.prepare_overrides" in text
    assert "stages.pack.params.supervision.depth=true" in text and "stages.pack.params.supervision.conf=true" in text
    assert text.endswith(f"; or leave it out of the mix (weight 0 in {flow_only / 'mixes' / 'two.yaml'})")
    messages = [r.getMessage() for r in caplog.records]
    at = messages.index(text)
    assert at < next(i for i, m in enumerate(messages) if m.startswith("starting a new run in"))


def test_a_mix_no_enabled_term_can_train_exits_2_naming_it_before_writing_the_run(shards, flow_only, tmp_path, capsys):
    run_dir = tmp_path / "run"
    # max_steps: without the check the run would start (and train 1 step): a failure, not a hang
    overrides = tiny_overrides(
        shards, run_dir, "mix=b_only", f"configs_dir={flow_only}", "trainer.max_steps=1", NO_FLOW
    )
    assert main(overrides) == 2
    err = capsys.readouterr().err
    assert err.startswith(
        "endo3r.training.train: error: no dataset of the mix can be trained by the enabled loss terms"
    )
    assert "dataset synthetic_b (mix weight 1, 100% of the clips drawn) trains nothing" in err
    assert "leave it out" not in err  # the mix holds nothing else
    assert not run_dir.exists()


def test_every_dataset_trainable_warns_nothing(shards, flow_only, caplog):
    sources = find_pack_sources(flow_only, "two", str(shards.cache), STAGE_OVERRIDES, 1)
    default = enabled_terms(compose([]))
    assert default == {"flow": 0.1, "depth": 1.0, "conf": 1.0}
    with caplog.at_level(logging.WARNING):
        assert check_trainable(sources, default, "two.yaml") == []
    assert untrainable_warnings(caplog) == []


def test_only_the_training_units_count(shards, monkeypatch):
    # the held-out sequence keeps every flag: the training mix never draws it, so the dataset trains nothing
    import pipeline.plan

    real = pipeline.plan.load_final

    def first_unit_unsupervised(plan):
        records = copy.deepcopy(real(plan))
        if records is not None and plan.spec.name == "pack":
            records[sorted(records)[0]].info["supervision"] = dict.fromkeys(("conf", "flow", "depth", "metric"), False)
        return records

    monkeypatch.setattr(pipeline.plan, "load_final", first_unit_unsupervised)
    (source,) = find_pack_sources(shards.configs, "synthetic", str(shards.cache), shards.overrides, 1)
    assert not any(source.supervision.flags.values())
    with pytest.raises(ValueError, match=r"dataset synthetic \(mix weight 1, 100% .* carry no supervision"):
        check_trainable([source], {"conf": 1.0}, "synthetic.yaml")
    (source,) = find_pack_sources(shards.configs, "synthetic", str(shards.cache), shards.overrides, 0)
    assert source.supervision.flags["conf"]  # with no hold-out, the second sequence trains


@pytest.mark.parametrize("record", [None, {"conf": True}, {"conf": 1, "flow": True, "depth": True, "metric": True}])
def test_a_malformed_supervision_record_is_refused_naming_the_manifest_and_unit(shards, monkeypatch, record):
    import pipeline.plan

    real = pipeline.plan.load_final

    def malformed(plan):
        records = copy.deepcopy(real(plan))
        records[sorted(records)[0]].info["supervision"] = record
        return records

    monkeypatch.setattr(pipeline.plan, "load_final", malformed)
    with pytest.raises(ValueError, match=r"manifest\.json: units\['.*'\]\.info\.supervision is .*, expected a mapping"):
        find_pack_sources(shards.configs, "synthetic", str(shards.cache), shards.overrides, 1)


def _sup(**kw) -> PackSupervision:
    fields = {
        "flags": dict.fromkeys(("conf", "flow", "depth", "metric"), False),
        "allowed": dict.fromkeys(("conf", "flow", "depth", "metric"), True),
        "depth_sources": ("none",),
        "video_depth": "none",
        "stereo": False,
        "manifest": "m.json",
    }
    return PackSupervision(**{**fields, **kw})


def test_the_advice_names_what_the_labels_lack():
    monocular = _sup()
    assert "stages.video_depth.params.backend=depth_anything_v2 (or video_depth_anything)" in monocular.missing("depth")
    assert "stereo" in _sup(stereo=True).missing("depth")
    assert "no GT or stereo depth" in monocular.missing("conf")
    assert "no GT camera poses (T_wc)" in _sup(depth_sources=("stereo",)).missing("conf")
    off = _sup(allowed={"conf": True, "flow": False, "depth": True, "metric": False})
    assert off.missing("flow") == (
        "flow: its pack was made with stages.pack.params.supervision.flow=false; prepare it again with "
        "stages.pack.params.supervision.flow=true"
    )


def test_the_warning_is_logged_on_rank_0_only_and_the_error_raised_on_every_rank(caplog, monkeypatch):
    """Under DDP every rank runs the start-up checks: the warning once, not once per GPU; each rank must stop."""
    from lightning.pytorch.utilities import rank_zero_only

    trainable = SimpleNamespace(name="a", weight=3.0, supervision=_sup(flags={**_sup().flags, "conf": True}))
    untrainable = SimpleNamespace(name="b", weight=1.0, supervision=_sup())
    for rank, count in ((0, 1), (1, 0)):
        monkeypatch.setattr(rank_zero_only, "rank", rank)
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            assert check_trainable([trainable, untrainable], {"conf": 1.0}, "mix.yaml") == ["b"]
        assert len(untrainable_warnings(caplog)) == count, rank
        with pytest.raises(ValueError, match=r"no dataset of the mix can be trained .*\n  dataset b "):
            check_trainable([untrainable], {"conf": 1.0}, "mix.yaml")
