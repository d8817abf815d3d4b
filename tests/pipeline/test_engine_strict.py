"""`strict_code`: stage source files in the cache key (opt-in). Off: keys exactly as before. On: editing a declared
code module makes that stage and its downstream stale (and `status` says why); bad module names fail clearly."""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import engine_toy
import pytest

from pipeline import StageSpec
from pipeline.cli import main
from pipeline.code import code_hashes, module_source
from pipeline.config import compose
from pipeline.explain import key_changes
from pipeline.keys import FileHashCache, fingerprint_source
from pipeline.plan import plan_dataset
from pipeline.runner import RunOptions, prepare
from pipeline.stage import Registry
from pipeline.store import KEY_NAME

REPO = Path(__file__).resolve().parents[2]
REG_MODULE = "strict_toyreg"
"""Registry module the fixture writes (toy stages with code lists), importable by name for the CLI."""

REGISTRY_SOURCE = """
import dataclasses

import engine_toy

STAGES = {
    "count": dataclasses.replace(engine_toy.STAGES["count"], code=("strict_backend_a",)),
    "double": engine_toy.STAGES["double"],
    "weighted": dataclasses.replace(engine_toy.STAGES["weighted"], code=("strict_backend_b",)),
}
make_source = engine_toy.make_source
"""


@dataclasses.dataclass
class Toy:
    cfg_dir: Path
    raw: Path
    mods: Path

    def backend(self, name: str) -> Path:
        return self.mods / f"{name}.py"


@pytest.fixture
def toy(tmp_path, monkeypatch):
    """Raw data, configs (stages count -> double, and weighted beside them) and code modules on sys.path."""
    mods = tmp_path / "mods"
    mods.mkdir()
    (mods / "strict_backend_a.py").write_text("OFFSET = 0\n")
    (mods / "strict_backend_b.py").write_text("OFFSET = 0\n")
    (mods / f"{REG_MODULE}.py").write_text(REGISTRY_SOURCE)
    monkeypatch.syspath_prepend(str(mods))
    raw = engine_toy.write_raw(tmp_path / "raw", n_units=2)
    cfg_dir = engine_toy.write_configs(
        tmp_path / "configs", raw, tmp_path / "cache", stages=("count", "double", "weighted"), registry=REG_MODULE
    )
    yield Toy(cfg_dir=cfg_dir, raw=raw, mods=mods)
    sys.modules.pop(REG_MODULE, None)


def _plans(cfg_dir: Path, overrides=(), registry=None):
    cfg = compose(cfg_dir, list(overrides), registry=registry)
    return plan_dataset(cfg, cfg.datasets["alpha"], FileHashCache(cfg.cache_root / "h.json", readonly=True)).stages


def _keys(cfg_dir: Path, overrides=(), registry=None) -> dict[str, str]:
    return {s: p.key for s, p in _plans(cfg_dir, overrides, registry).items()}


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _todays_key(stage: str, params: dict, inputs: dict) -> str:
    """The key formula from before code could be keyed, written out independently of pipeline.keys."""
    payload = {"stage": stage, "version": 1, "dataset": "alpha", "params": params, "inputs": inputs}
    payload["hashed_files"] = {}
    return _sha(json.dumps(payload, sort_keys=True, separators=(",", ":")))


def test_strict_off_keys_are_todays_keys(toy):
    fp = fingerprint_source(engine_toy.FolderSource(str(toy.raw)), ["u0", "u1"])
    count = _todays_key("count", {"scale": 1, "tag": "a"}, {"raw": fp})
    expected = {
        "count": count,
        "double": _todays_key("double", {"factor": 2}, {"count": count}),
        "weighted": _todays_key("weighted", {"weights": ""}, {"raw": fp}),
    }
    # the default, an explicit false and a registry without any code lists all give the old keys
    assert _keys(toy.cfg_dir) == expected
    assert _keys(toy.cfg_dir, ["strict_code=false"]) == expected
    plain = Registry(STAGES=dict(engine_toy.STAGES), make_source=engine_toy.make_source)
    assert _keys(toy.cfg_dir, registry=plain) == expected
    assert all("code" not in p.key_info() for p in _plans(toy.cfg_dir).values())


def test_strict_off_key_json_has_no_code(toy):
    cfg = compose(toy.cfg_dir, [])
    assert prepare(cfg, RunOptions()).ok
    for stage, plan in _plans(toy.cfg_dir).items():
        info = json.loads((plan.dirs.final / KEY_NAME).read_text())
        assert "code" not in info and info["key"] == plan.key, stage


def test_strict_on_keys_hold_source_hashes(toy):
    plans = _plans(toy.cfg_dir, ["strict_code=true"])
    toy_src = Path(engine_toy.__file__).read_text()
    assert plans["count"].code == {
        "engine_toy": _sha(toy_src),
        "strict_backend_a": _sha(toy.backend("strict_backend_a").read_text()),
    }
    assert plans["double"].code == {"engine_toy": _sha(toy_src)}  # its own module is always included
    assert plans["count"].key_info()["code"] == plans["count"].code
    off = _keys(toy.cfg_dir)
    assert all(plans[s].key != off[s] for s in off)
    assert _keys(toy.cfg_dir, ["strict_code=true"]) == {s: p.key for s, p in plans.items()}  # deterministic


def test_editing_code_stales_the_stage_and_its_downstream_only(toy):
    before = _keys(toy.cfg_dir, ["strict_code=true"])
    off_before = _keys(toy.cfg_dir)
    toy.backend("strict_backend_a").write_text("OFFSET = 1\n")
    after = _keys(toy.cfg_dir, ["strict_code=true"])
    assert after["count"] != before["count"]
    assert after["double"] != before["double"]  # through its input key
    assert after["weighted"] == before["weighted"]
    assert _keys(toy.cfg_dir) == off_before  # strict off ignores code

    toy.backend("strict_backend_b").write_text("OFFSET = 2\n")
    again = _keys(toy.cfg_dir, ["strict_code=true"])
    assert again["weighted"] != after["weighted"]
    assert again["count"] == after["count"] and again["double"] == after["double"]

    # the content is keyed, not the mtime: rewriting the same bytes keeps every key
    toy.backend("strict_backend_b").write_text("OFFSET = 2\n")
    assert _keys(toy.cfg_dir, ["strict_code=true"]) == again


def _table(capsys, cfg_dir: Path, *flags: str) -> dict[str, str]:
    """`python -m pipeline status` row of dataset alpha: stage -> cell."""
    assert main(["status", "--configs-dir", str(cfg_dir), *flags]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = lines[0].split()
    row = next(line for line in lines if line.startswith("alpha"))
    # cells are padded to the column widths of the header line
    starts = [lines[0].index(h) for h in header]
    cells = [row[a:b].strip() for a, b in zip(starts, [*starts[1:], None])]
    return dict(zip(header, cells))


def test_status_and_prepare_after_a_code_edit(toy, tmp_path, capsys):
    calls = tmp_path / "calls"
    knobs = [f"stages.{s}.runtime.calls_dir={calls}" for s in ("count", "double", "weighted")]
    run = ["prepare", "--configs-dir", str(toy.cfg_dir), "--strict-code", *knobs]
    assert main(run) == 0
    capsys.readouterr()
    assert _table(capsys, toy.cfg_dir, "--strict-code") == {
        "dataset": "alpha",
        "count": "cached",
        "double": "cached",
        "weighted": "cached",
    }
    toy.backend("strict_backend_a").write_text("OFFSET = 1\n")
    table = _table(capsys, toy.cfg_dir, "--strict-code")
    assert table["count"] == "stale (code strict_backend_a changed)"
    assert table["double"] == "stale (input count changed)"
    assert table["weighted"] == "cached"
    # the same cache seen without strict_code: those keys were never made
    # ... but they are cached under the recorded --strict-code prepare: the footnote says so
    assert _table(capsys, toy.cfg_dir)["weighted"] == "stale (strict_code turned off (code no longer keyed)) [1]"

    assert main(run) == 0
    capsys.readouterr()
    # count and double ran again (call number 1), weighted only once
    expected = [f"{s}-{u}-{n}" for s in ("count", "double") for u in ("u0", "u1") for n in (0, 1)]
    expected += ["weighted-u0-0", "weighted-u1-0"]
    assert sorted(p.name for p in calls.iterdir()) == sorted(expected)
    assert set(_table(capsys, toy.cfg_dir, "strict_code=true").values()) == {"alpha", "cached"}


def test_key_changes_names_code_modules():
    base = {"version": 1, "params": {}, "inputs": {}, "hashed_files": {}}
    old = {**base, "code": {"pkg.a": "1", "pkg.b": "2", "pkg.gone": "3"}}
    new = {**base, "code": {"pkg.a": "1", "pkg.b": "9", "pkg.new": "4"}}
    assert key_changes(old, new) == ["code pkg.b changed", "code pkg.gone removed", "code pkg.new added"]
    assert key_changes(base, new) == ["strict_code turned on (code now keyed)"]
    assert key_changes(old, base) == ["strict_code turned off (code no longer keyed)"]
    assert key_changes(old, dict(old)) == []
    # the stage's own cause (its code) is listed before what merely echoes upstream changes
    moved = {**new, "version": 2, "inputs": {"up": "x"}, "params": {"p": 1}}
    assert key_changes(old, moved)[:3] == ["version 1 -> 2", "code pkg.b changed", "code pkg.gone removed"]
    assert key_changes(old, moved)[-2:] == ["p: (unset) -> 1", "input up added"]


def _registry_with_code(code: tuple[str, ...]) -> Registry:
    stages = dict(engine_toy.STAGES)
    stages["count"] = dataclasses.replace(stages["count"], code=code)
    return Registry(STAGES=stages, make_source=engine_toy.make_source)


@pytest.mark.parametrize(
    ("module", "says"),
    [
        ("strict_no_such_module", "cannot be found"),
        ("strict_no_such_pkg.sub", "cannot be found"),
        ("sys", "has no source file"),
    ],
)
def test_unresolvable_module_is_a_clear_error(toy, module, says):
    reg = _registry_with_code((module,))
    assert _keys(toy.cfg_dir, registry=reg)  # strict off never looks the modules up
    with pytest.raises(ValueError, match=rf"stage 'count': code module '{module}' {says}"):
        compose(toy.cfg_dir, ["strict_code=true"], registry=reg)
    with pytest.raises(ValueError, match=rf"stage 'count': code module '{module}' {says}"):
        code_hashes(reg.STAGES["count"])


def test_cli_reports_a_missing_module_and_exits_2(toy, capsys):
    toy.backend(REG_MODULE).write_text(REGISTRY_SOURCE.replace('"strict_backend_b"', '"strict_backend_missing"'))
    assert main(["status", "--configs-dir", str(toy.cfg_dir), "--strict-code"]) == 2
    err = capsys.readouterr().err
    assert "stage 'weighted': code module 'strict_backend_missing' cannot be found" in err


@pytest.mark.parametrize("code", ["engine_toy", ("bad-name",), ("a..b",), (3,)])
def test_stage_spec_refuses_malformed_code(code):
    with pytest.raises(ValueError, match="code must be a tuple of dotted module names"):
        dataclasses.replace(engine_toy.STAGES["count"], code=code)


def test_stage_module_comes_first_without_repeats():
    spec = dataclasses.replace(engine_toy.STAGES["count"], code=("engine_toy", "json", "json"))
    assert spec.code_modules == ("engine_toy", "json")
    assert isinstance(spec, StageSpec)


def _project_imports(module: str) -> set[str]:
    """Project modules (endo3r.*, stages.*) a module imports anywhere in its source (lazy imports included)."""
    tree = ast.parse(Path(module_source(module, "-")).read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in ("endo3r", "stages"):
            out.add(node.module)
    return out


def test_project_registry_composes_strict_and_every_module_resolves():
    cfg = compose(REPO / "configs", ["strict_code=true"])
    assert cfg.strict_code
    for name, spec in cfg.registry.STAGES.items():
        assert spec.code_modules[0] == f"stages.{name}"
        hashes = code_hashes(spec)
        assert list(hashes) == list(spec.code_modules)
        for module in spec.code_modules:
            path = Path(module_source(module, name))
            assert path.is_relative_to(REPO) and hashes[module] == hashlib.sha256(path.read_bytes()).hexdigest()
        if spec.code:
            # a declared list misses nothing the stage imports from the project (packages' __init__ aside)
            missing = {m for m in _project_imports(f"stages.{name}") if m != "endo3r.backends"}
            assert missing <= set(spec.code_modules), (name, missing - set(spec.code_modules))
    for name in ("rectify", "stereo_depth", "optical_flow", "pack"):
        assert cfg.registry.STAGES[name].code, name
