"""README "Extending": a registration that is missing fails with a message naming what to add where.

One test per registration point: a dataset adapter (`endo3r.data.ADAPTERS`), a data-prep stage (the registry's
`STAGES`), a memory policy (`@register_policy` + the import in `endo3r/model/__init__.py`) and a loss term
(`TERMS` and its branch in `endo3r/losses/criterion.py`).
"""

from __future__ import annotations

import sys
import uuid
from pathlib import Path

import pytest
import torch

import endo3r.model
from endo3r.data import open_dataset
from endo3r.geometry.camera import PIXEL_CENTRE
from endo3r.losses import Criterion, criterion
from endo3r.model import build_policy
from pipeline.config import compose

# --- dataset adapters ------------------------------------------------------------------------------------------


def test_unknown_adapter_says_where_to_register(tmp_path):
    with pytest.raises(ValueError, match="unknown adapter 'kitti'") as err:
        open_dataset("kitti", tmp_path, {})
    msg = str(err.value)
    assert "endo3r/data/kitti.py" in msg and "ADAPTERS" in msg and "endo3r/data/__init__.py" in msg


def test_unregistered_adapter_module_is_named(tmp_path):
    # endo3r/data/layouts.py is a module of the package that no ADAPTERS entry points at, as a new unregistered
    # adapter module would be.
    with pytest.raises(ValueError, match=r"endo3r/data/layouts\.py exists but is not registered.*ADAPTERS"):
        open_dataset("layouts", tmp_path, {})


# --- data-prep stages ------------------------------------------------------------------------------------------


def _configs(root: Path, registry: str, stages: str) -> Path:
    """A configs folder whose one mix holds one dataset `d` listing `stages`."""
    cfg = root / "configs"
    (cfg / "mixes").mkdir(parents=True)
    (cfg / "datasets").mkdir()
    (cfg / "prepare.yaml").write_text(f"registry: {registry}\nmix: m\ncache_root: {root / 'cache'}\n")
    (cfg / "mixes" / "m.yaml").write_text("datasets: [{name: d, weight: 1.0}]\n")
    (cfg / "datasets" / "d.yaml").write_text(f"name: d\nsource: {{root: {root / 'raw'}}}\nstages: {stages}\n")
    return cfg


def test_unknown_stage_names_the_projects_registry(tmp_path):
    cfg = _configs(tmp_path, "stages", "[rectify, image_gradient]")
    with pytest.raises(ValueError, match=r"d\.yaml: stages: unknown stage 'image_gradient'; valid stages") as err:
        compose(cfg, [])
    msg = str(err.value)
    assert "STAGES dict of" in msg and str(Path("stages") / "__init__.py") in msg
    with pytest.raises(ValueError, match=r"command line: stages\.image_gradient: unknown stage.*STAGES dict of"):
        compose(cfg, ["stages.image_gradient.params.ksize=3"])


@pytest.fixture
def registry_package(tmp_path, monkeypatch):
    """An importable registry package with an empty STAGES and a stage module `brightness` not registered in it."""
    name = f"ext_registry_{uuid.uuid4().hex[:8]}"
    pkg = tmp_path / "pkgs" / name
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("STAGES = {}\n\n\ndef make_source(dataset, cfg):\n    return None\n")
    (pkg / "brightness.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path / "pkgs"))
    yield name, pkg
    for mod in [m for m in sys.modules if m == name or m.startswith(name + ".")]:
        del sys.modules[mod]


def test_unregistered_stage_module_is_named(tmp_path, registry_package):
    name, pkg = registry_package
    cfg = _configs(tmp_path, name, "[brightness]")
    with pytest.raises(ValueError, match=rf"module {name}\.brightness exists but is not registered") as err:
        compose(cfg, [])
    assert str(pkg / "__init__.py") in str(err.value)


# --- memory policies -------------------------------------------------------------------------------------------


def test_unknown_policy_says_how_to_register():
    with pytest.raises(ValueError, match="unknown memory policy 'every_other'; registered:") as err:
        build_policy("every_other")
    msg = str(err.value)
    assert "@register_policy('every_other')" in msg and "endo3r/model/__init__.py" in msg
    assert "'endo3r.model.memory_every_other'" in msg


def test_unimported_policy_module_is_named(tmp_path, monkeypatch):
    # A policy module that exists but that endo3r/model/__init__.py does not import: its decorator never ran.
    (tmp_path / "memory_every_other.py").write_text("raise RuntimeError('must not be imported by the check')\n")
    monkeypatch.setattr(endo3r.model, "__path__", [*endo3r.model.__path__, str(tmp_path)])
    with pytest.raises(ValueError, match=r"endo3r\.model\.memory_every_other exists but is not imported") as err:
        build_policy("every_other")
    assert "endo3r/model/__init__.py" in str(err.value)
    assert "endo3r.model.memory_every_other" not in sys.modules


# --- loss terms ------------------------------------------------------------------------------------------------


def test_unknown_loss_weight_says_where_terms_are_registered():
    with pytest.raises(ValueError, match=r"unknown loss weight\(s\) \['smooth'\]") as err:
        Criterion(weights={"smooth": 0.1}, principal_point=PIXEL_CENTRE)
    msg = str(err.value)
    assert "TERMS" in msg and "DEFAULT_WEIGHTS" in msg and "endo3r/losses/criterion.py" in msg


def test_term_without_a_branch_fails_instead_of_running_another(monkeypatch):
    # A term added to TERMS and DEFAULT_WEIGHTS but not to Criterion._total once silently computed L_dep.
    monkeypatch.setattr(criterion, "TERMS", (*criterion.TERMS, "smooth"))
    monkeypatch.setitem(criterion.DEFAULT_WEIGHTS, "smooth", 0.0)
    crit = Criterion(weights={"flow": 0, "depth": 0, "conf": 0, "smooth": 1.0}, principal_point=PIXEL_CENTRE)
    assert crit.active_terms() == ["smooth"]
    B, T, H, W = 1, 2, 8, 8
    pred = {"pts3d_world": torch.rand(B, T, H, W, 3) + 1.0, "conf": torch.full((B, T, H, W), 2.0)}
    batch = {
        "sup": {"depth": torch.tensor([True])},
        "depth_pseudo": torch.rand(B, T, H, W) + 0.5,
        "depth_pseudo_valid": torch.ones(B, T, H, W, dtype=torch.bool),
    }
    with pytest.raises(ValueError, match=r"loss term 'smooth' is in TERMS but Criterion\._total has no branch"):
        crit(pred, batch)
