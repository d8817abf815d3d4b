"""`compose` notes the environment variables its own `${oc.env:...}` read (`PrepareConfig.env_read`), without
replacing omegaconf's `oc.env` for the rest of the process; `prepare` records exactly those, and a recorded
invocation composes again under them without touching the process environment."""

from __future__ import annotations

import os
import subprocess
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import engine_toy
from omegaconf import OmegaConf
from test_engine_run import Toy

from pipeline.cli import main
from pipeline.config import _env_targets, compose
from pipeline.history import compose_invocation, read_history
from pipeline.stage import StageSpec

REPO = Path(__file__).resolve().parents[2]


def _env_toy(tmp_path: Path, var: str = "TOY_RAW") -> tuple[Toy, Path]:
    """A toy whose dataset root is `${oc.env:<var>}/alpha`; returns it and the folder holding `alpha`."""
    toy = Toy(tmp_path)
    parent = tmp_path / "rawroot"
    parent.mkdir()
    toy.raw.rename(parent / "alpha")
    (toy.cfg_dir / "datasets" / "alpha.yaml").write_text(
        f"name: alpha\nsource:\n  root: ${{oc.env:{var}}}/alpha\nstages: [count, double]\n"
    )
    return toy, parent


def test_each_composition_carries_the_variables_it_read(tmp_path, monkeypatch):
    toy, parent = _env_toy(tmp_path)
    monkeypatch.setenv("TOY_RAW", "/first")
    monkeypatch.setenv("TOY_UNUSED", "never read")
    first = compose(toy.cfg_dir)
    monkeypatch.setenv("TOY_RAW", str(parent))
    second = compose(toy.cfg_dir, ["stages.count.params.tag=${oc.env:TOY_TAG,b}"])
    assert first.env_read == {"TOY_RAW": "/first"}
    assert second.env_read == {"TOY_RAW": str(parent), "TOY_TAG": None}  # unset: None, and its default was used
    assert second.datasets["alpha"].source["root"] == f"{parent}/alpha"
    assert second.datasets["alpha"].params["count"].tag == "b"
    assert first.env_read == {"TOY_RAW": "/first"}  # the later composition did not add to the earlier one


def test_a_config_that_reads_no_variable_records_none(tmp_path, monkeypatch):
    toy = Toy(tmp_path)
    assert toy.cfg().env_read == {}
    monkeypatch.chdir(tmp_path)
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir)]) == 0
    (inv,) = read_history(toy.cache)
    assert inv.env == ()  # recorded as "read nothing", not as unknown (None)


def test_prepare_records_what_its_composition_read(tmp_path, monkeypatch):
    toy, parent = _env_toy(tmp_path)
    monkeypatch.setenv("TOY_RAW", str(parent))
    assert OmegaConf.create({"x": "${oc.env:TOY_OTHER,/h}"}).x == "/h"  # a read outside any composition: nobody's
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir), "stages.count.params.tag=${oc.env:TOY_TAG,z}"]) == 0
    (inv,) = read_history(toy.cache)
    assert dict(inv.env) == {"TOY_RAW": str(parent), "TOY_TAG": None}


def test_a_recorded_environment_is_read_without_changing_the_process_one(tmp_path, monkeypatch):
    toy, parent = _env_toy(tmp_path)
    monkeypatch.setenv("TOY_RAW", str(parent))
    assert main(["prepare", "--configs-dir", str(toy.cfg_dir), "stages.count.params.scale=3"]) == 0
    (inv,) = read_history(toy.cache)
    monkeypatch.setenv("TOY_RAW", "/elsewhere")
    cfg, moved = compose_invocation(inv, toy.cfg_dir, toy.cache)
    assert not moved and cfg.datasets["alpha"].source["root"] == f"{parent}/alpha"
    assert cfg.env_read == {"TOY_RAW": str(parent)} and os.environ["TOY_RAW"] == "/elsewhere"
    # given values win over the process's, an unset one included
    given = compose(toy.cfg_dir, ["stages.count.params.tag=${oc.env:TOY_TAG,dflt}"], env={"TOY_RAW": "/g"})
    alpha = given.datasets["alpha"]
    assert alpha.source["root"] == "/g/alpha" and alpha.params["count"].tag == "dflt"
    monkeypatch.setenv("TOY_TAG", "set here")
    unset = compose(toy.cfg_dir, ["stages.count.params.tag=${oc.env:TOY_TAG,dflt}"], env={"TOY_TAG": None})
    assert unset.datasets["alpha"].params["count"].tag == "dflt" and unset.env_read["TOY_TAG"] is None
    assert os.environ["TOY_TAG"] == "set here"


@dataclass
class _EnvDefaultParams:
    model: str = "${oc.env:TOY_WEIGHTS,w}/model"
    """A default that reads the environment, as stages/video_depth.py's weights path does."""


def test_a_params_default_that_reads_the_environment_is_recorded(tmp_path, monkeypatch):
    spec = StageSpec(
        name="envdefault",
        version=1,
        inputs=("raw",),
        Params=_EnvDefaultParams,
        Runtime=engine_toy.ToyRuntime,
        run_unit=engine_toy.run_count,
    )
    registry = types.SimpleNamespace(STAGES={"envdefault": spec}, make_source=engine_toy.make_source)
    toy = Toy(tmp_path, stages=("envdefault",))
    monkeypatch.setenv("TOY_WEIGHTS", "/weights")
    cfg = compose(toy.cfg_dir, registry=registry)
    assert cfg.datasets["alpha"].params["envdefault"].model == "/weights/model"
    assert cfg.env_read == {"TOY_WEIGHTS": "/weights"}


def test_only_unescaped_oc_env_interpolations_are_redirected(monkeypatch):
    monkeypatch.setenv("A", "a-value")
    monkeypatch.setenv("B", "b-value")
    assert _env_targets("\\${oc.env:A}") == "\\${oc.env:A}"  # escaped: a literal string, read by nobody
    for text in ("${oc.env:A}", "x${ oc.env :A,${oc.env:B}}", "\\\\${oc.env:A}"):
        new = _env_targets(text)
        assert "oc.env" not in new and OmegaConf.create({"v": new}).v == OmegaConf.create({"v": text}).v
    assert _env_targets({"a": ["${oc.env:A,1}", 3], "b": "${oc.select:a}"}) == {
        "a": ["${_pipeline_env:A,1}", 3],
        "b": "${oc.select:a}",
    }


def test_omegaconf_keeps_its_own_oc_env_and_its_reads_are_not_recorded(tmp_path):
    # A fresh interpreter: the resolver table before anything of pipeline is imported is the reference.
    toy, parent = _env_toy(tmp_path)
    code = (
        "import sys\n"
        "from omegaconf import OmegaConf\n"
        "from omegaconf.basecontainer import BaseContainer\n"
        "before = BaseContainer._resolvers['oc.env']\n"
        "import pipeline, pipeline.cli, pipeline.gc, pipeline.history, pipeline.status\n"
        "from pipeline.config import compose\n"
        "cfg = compose(sys.argv[1])\n"
        "assert BaseContainer._resolvers['oc.env'] is before, 'oc.env was replaced'\n"
        "value = OmegaConf.create({'a': '${oc.env:HOME}'}).a\n"
        "again = compose(sys.argv[1])\n"
        "assert value == '/home/toy' and BaseContainer._resolvers['oc.env'] is before\n"
        "print(sorted(cfg.env_read.items()), sorted(again.env_read.items()))\n"
    )
    env = {
        **os.environ,
        "HOME": "/home/toy",
        "TOY_RAW": str(parent),
        "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), str(REPO)]),
    }
    out = subprocess.run(
        [sys.executable, "-c", code, str(toy.cfg_dir)], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    reads = f"[('TOY_RAW', '{parent}')]"
    assert out.stdout.strip() == f"{reads} {reads}"


def _restore_resolvers_after(monkeypatch) -> None:
    """Put omegaconf's resolver table back after the test (clear_resolvers replaces it with a new dict)."""
    from omegaconf.basecontainer import BaseContainer

    monkeypatch.setattr(BaseContainer, "_resolvers", dict(BaseContainer._resolvers))


def test_composition_still_works_after_someone_clears_the_resolvers(tmp_path, monkeypatch):
    toy, parent = _env_toy(tmp_path)
    monkeypatch.setenv("TOY_RAW", str(parent))
    compose(toy.cfg_dir)
    _restore_resolvers_after(monkeypatch)
    OmegaConf.clear_resolvers()  # drops every custom resolver, ours included; oc.* come back
    assert compose(toy.cfg_dir).env_read == {"TOY_RAW": str(parent)}


def test_the_helpers_work_outside_a_composition_even_after_clear_resolvers(monkeypatch):
    from pipeline.config import build_typed, parse_overrides

    monkeypatch.setenv("TOY_WEIGHTS", "/w")
    monkeypatch.setenv("TOY_W", "/w")
    _restore_resolvers_after(monkeypatch)
    OmegaConf.clear_resolvers()
    assert build_typed(_EnvDefaultParams, []).model == "/w/model"
    OmegaConf.clear_resolvers()
    assert parse_overrides(["a=${oc.env:TOY_W}"]) == {"a": "/w"}
