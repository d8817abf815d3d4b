"""One name per concept, checked mechanically where a rule can be stated exactly.

- A stage has one name: its module file, `SPEC.name`, its key in `stages.STAGES` (which names the cache folder),
  its `configs/stages/<name>.yaml` and the stage keys of every dataset's and mix's `params:` block.
- A camera transform is never a bare "pose": no array-typed argument or field is named pose / c2w / extrinsics.
- Config files and command-line schemas do not use synonyms of the names the project settled on (`out`, `ckpt`,
  `conf`, `fov`, `depth_pseudo`, `policy`, `K`, `configs_dir`).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
from omegaconf import OmegaConf

import stages

REPO = Path(__file__).resolve().parents[1]
CODE_DIRS = ("endo3r", "stages", "pipeline", "bench")

# Synonyms of a settled name -> the settled name (what the message tells the author to use instead).
KEY_SYNONYMS = {
    "output": "out",
    "output_dir": "out",
    "outdir": "out",
    "checkpoint": "ckpt",
    "checkpoint_path": "ckpt",
    "ckpt_file": "ckpt",
    "confidence": "conf",
    "conf_threshold": "conf_thresh",
    "confidence_threshold": "conf_thresh",
    "field_of_view": "fov",
    "pseudo_depth": "depth_pseudo",
    "memory_policy": "policy",
    "mem_policy": "policy",
    "camera_matrix": "K",
    "config_dir": "configs_dir",
}
FLAG_SYNONYMS = {"--output": "--out", "--output-dir": "--out", "--out-dir": "--out", "--outdir": "--out",
                 "--checkpoint": "--ckpt", "--confidence": "--conf", "--config-dir": "--configs-dir"}  # fmt: skip
TRANSFORM_SYNONYMS = {"pose", "poses", "c2w", "w2c", "cam2world", "world2cam", "extrinsic", "extrinsics",
                      "camera_pose", "cam_pose"}  # fmt: skip
ARRAY_TYPES = re.compile(r"\b(ndarray|Tensor|ArrayLike)\b")

# Modules whose dataclasses are key=value command-line or config schemas.
SCHEMA_FILES = (
    "endo3r/options.py",
    "endo3r/reconstruct.py",
    "endo3r/demo.py",
    "endo3r/evaluation/evaluate.py",
    "endo3r/data/check.py",
    "endo3r/training/train.py",
    "endo3r/training/data.py",
    "pipeline/config.py",
    *(f"stages/{name}.py" for name in stages.STAGES),
)


def _trees(dirs=CODE_DIRS):
    for d in dirs:
        for path in sorted((REPO / d).rglob("*.py")):
            yield path.relative_to(REPO), ast.parse(path.read_text(), filename=str(path))


def _class_fields(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            for st in node.body:
                if isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name):
                    yield node.name, st.target.id, ast.unparse(st.annotation), st.lineno


def _yaml_keys(node, prefix=""):
    if isinstance(node, dict):
        for key, value in node.items():
            yield f"{prefix}{key}", str(key)
            yield from _yaml_keys(value, f"{prefix}{key}.")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _yaml_keys(value, f"{prefix}{i}.")


def _load_yaml(path: Path) -> dict:
    return OmegaConf.to_container(OmegaConf.load(path), resolve=False) or {}


@pytest.mark.parametrize("name", sorted(stages.STAGES))
def test_a_stage_has_one_name_across_module_spec_and_config(name):
    spec = stages.STAGES[name]
    module = spec.run_unit.__module__
    assert module == f"stages.{name}", f"stage {name!r} is run by {module}, expected stages/{name}.py"
    assert (REPO / "stages" / f"{name}.py").is_file()
    config = REPO / "configs" / "stages" / f"{name}.yaml"
    if config.exists():
        first = config.read_text().splitlines()[0]
        assert first.startswith(f"# Stage `{name}` (stages/{name}.py)"), f"{config}: first line {first!r}"


def test_every_stage_config_and_params_block_names_a_registered_stage():
    bad = [p.name for p in (REPO / "configs" / "stages").glob("*.yaml") if p.stem not in stages.STAGES]
    assert not bad, f"configs/stages/ files without a stage of that name: {bad}; stages: {sorted(stages.STAGES)}"
    problems = []
    for path in sorted((REPO / "configs" / "datasets").glob("*.yaml")) + sorted(
        (REPO / "configs" / "mixes").glob("*.yaml")
    ):
        cfg = _load_yaml(path)
        listed = set(cfg.get("stages") or []) if "datasets" in path.parts else set(stages.STAGES)
        problems += [f"{path.relative_to(REPO)}: stages: {s}" for s in listed - set(stages.STAGES)]
        problems += [f"{path.relative_to(REPO)}: params.{k}" for k in (cfg.get("params") or {}) if k not in listed]
    assert not problems, f"stage names that are not registered (or not listed by the dataset): {problems}"


def test_no_camera_transform_is_called_a_bare_pose():
    found = []
    for rel, tree in _trees():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                args = node.args.posonlyargs + node.args.args + node.args.kwonlyargs
                found += [
                    f"{rel}:{a.lineno} argument {a.arg!r} of {node.name}"
                    for a in args
                    if a.arg in TRANSFORM_SYNONYMS and a.annotation is not None
                    and ARRAY_TYPES.search(ast.unparse(a.annotation))
                ]  # fmt: skip
        found += [
            f"{rel}:{line} field {cls}.{name}"
            for cls, name, ann, line in _class_fields(tree)
            if name in TRANSFORM_SYNONYMS and ARRAY_TYPES.search(ann)
        ]
    assert not found, f"name camera transforms by direction (T_wc camera-to-world, T_cw world-to-camera): {found}"


def test_config_keys_use_the_settled_names():
    found = []
    for path in sorted((REPO / "configs").rglob("*.yaml")):
        for dotted, key in _yaml_keys(_load_yaml(path)):
            if key in KEY_SYNONYMS:
                found.append(f"{path.relative_to(REPO)}: {dotted} (use {KEY_SYNONYMS[key]})")
    assert not found, found


def test_command_line_schemas_and_flags_use_the_settled_names():
    found = []
    for rel in SCHEMA_FILES:
        tree = ast.parse((REPO / rel).read_text())
        found += [
            f"{rel}:{line} {cls}.{name} (use {KEY_SYNONYMS[name]})"
            for cls, name, _, line in _class_fields(tree)
            if name in KEY_SYNONYMS
        ]
    for rel, tree in _trees():
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument":
                found += [
                    f"{rel}:{node.lineno} {a.value} (use {FLAG_SYNONYMS[a.value]})"
                    for a in node.args
                    if isinstance(a, ast.Constant) and a.value in FLAG_SYNONYMS
                ]
    assert not found, found


def test_the_checks_catch_what_they_forbid(tmp_path):
    """The scanners above find an offending name (so a passing run means there is none, not a blind scan)."""
    tree = ast.parse(
        "import numpy as np\n"
        "from dataclasses import dataclass\n"
        "@dataclass\nclass Options:\n    output: str = ''\n    pose: np.ndarray | None = None\n"
        "def f(c2w: np.ndarray, weights: dict): ...\n"
        "p.add_argument('--checkpoint')\n"
    )
    fields = {name for _, name, _, _ in _class_fields(tree)}
    assert fields & set(KEY_SYNONYMS) == {"output"}
    assert [n for _, n, a, _ in _class_fields(tree) if n in TRANSFORM_SYNONYMS and ARRAY_TYPES.search(a)] == ["pose"]
    fn = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef))
    flagged = [
        a.arg for a in fn.args.args if a.arg in TRANSFORM_SYNONYMS and ARRAY_TYPES.search(ast.unparse(a.annotation))
    ]
    assert flagged == ["c2w"]
    keys = dict(_yaml_keys({"a": {"checkpoint": 1, "ok": [{"confidence": 2}]}}))
    assert set(keys.values()) & set(KEY_SYNONYMS) == {"checkpoint", "confidence"}
    call = next(
        n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "attr", None) == "add_argument"
    )
    assert call.args[0].value in FLAG_SYNONYMS
