"""The configs lookup (`endo3r.paths`) and a non-editable install: the wheel carries the configs, and the inference
commands run from it in another folder without the source tree."""

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from endo3r import paths

REPO = Path(__file__).resolve().parents[1]


def fake_package(root: Path, *, pyproject: str | None, configs: bool, shipped: bool) -> Path:
    """A fake layout: `root/endo3r/` plus, as asked, `root/pyproject.toml`, `root/configs/`, `endo3r/_configs/`.
    Each configs folder gets a marker file naming it, so a test sees which one was picked."""
    package = root / "endo3r"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    if pyproject is not None:
        (root / "pyproject.toml").write_text(pyproject)
    if configs:
        (root / "configs").mkdir()
        (root / "configs" / "which").write_text("checkout")
    if shipped:
        (package / "_configs").mkdir()
        (package / "_configs" / "which").write_text("installed")
    return package


OURS = '[project]\nname = "endo3r"\nversion = "0.1.0"\n'


@pytest.fixture(autouse=True)
def no_override(monkeypatch):
    monkeypatch.delenv(paths.ENV_VAR, raising=False)


def test_checkout_uses_the_top_level_configs_even_when_a_shipped_copy_exists(tmp_path):
    package = fake_package(tmp_path, pyproject=OURS, configs=True, shipped=True)
    path, why = paths.configs_source(package)
    assert (path, why) == ((tmp_path / "configs").resolve(), "checkout")
    assert (path / "which").read_text() == "checkout"


def test_installed_wheel_uses_the_shipped_copy(tmp_path):
    site = tmp_path / "site-packages"
    package = fake_package(site, pyproject=None, configs=False, shipped=True)
    assert paths.source_checkout(package) is None
    path, why = paths.configs_source(package)
    assert why == "installed" and (path / "which").read_text() == "installed"


def test_a_foreign_configs_folder_in_site_packages_is_not_taken_for_a_checkout(tmp_path):
    # another distribution's pyproject.toml / configs/ next to our package must not shadow the shipped copy
    site = tmp_path / "site-packages"
    package = fake_package(site, pyproject='[project]\nname = "endo3r-tools"\n', configs=True, shipped=True)
    path, why = paths.configs_source(package)
    assert why == "installed" and (path / "which").read_text() == "installed"


def test_env_var_overrides_checkout_and_shipped_copy(tmp_path, monkeypatch):
    package = fake_package(tmp_path / "repo", pyproject=OURS, configs=True, shipped=True)
    mine = tmp_path / "my configs"
    mine.mkdir()
    monkeypatch.setenv(paths.ENV_VAR, str(mine))
    assert paths.configs_source(package) == (mine.resolve(), "env")


def test_env_var_naming_no_folder_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv(paths.ENV_VAR, str(tmp_path / "missing"))
    with pytest.raises(ValueError, match=r"ENDO3R_CONFIGS=.*missing.*expected a folder"):
        paths.configs_dir()
    (tmp_path / "file.yaml").write_text("a: 1\n")
    monkeypatch.setenv(paths.ENV_VAR, str(tmp_path / "file.yaml"))
    with pytest.raises(ValueError, match="is a file"):
        paths.configs_dir()


def test_no_configs_anywhere_names_the_places_and_the_env_var(tmp_path):
    package = fake_package(tmp_path, pyproject=OURS, configs=False, shipped=False)
    with pytest.raises(FileNotFoundError) as err:
        paths.configs_dir(package)
    assert str(tmp_path / "configs") in str(err.value) and "ENDO3R_CONFIGS" in str(err.value)


def test_this_checkout_resolves_to_its_top_level_configs():
    assert paths.configs_source() == ((REPO / "configs").resolve(), "checkout")


def test_modules_read_the_configs_through_the_lookup_at_call_time(tmp_path, monkeypatch):
    from endo3r.model.config import load_model_config
    from endo3r.training import train

    copy = tmp_path / "configs"
    shutil.copytree(REPO / "configs", copy)
    tiny = copy / "model" / "tiny.yaml"
    depth = load_model_config("tiny").enc_depth
    edited = OmegaConf.load(tiny)
    edited.enc_depth = depth + 1
    OmegaConf.save(edited, tiny)
    (copy / "model" / "only_here.yaml").write_text((REPO / "configs" / "model" / "tiny.yaml").read_text())
    monkeypatch.setenv(paths.ENV_VAR, str(copy))
    assert load_model_config("tiny").enc_depth == depth + 1
    assert load_model_config("only_here").enc_depth == depth  # a name only the copy has
    (copy / "train" / "only_here.yaml").write_text("trainer: {max_steps: 7}\n")
    assert train.compose(["exp=only_here"]).trainer.max_steps == 7  # train reads the copy's train/ too
    monkeypatch.delenv(paths.ENV_VAR)
    with pytest.raises(ValueError, match="only_here"):
        load_model_config("only_here")


def test_no_module_locates_configs_relative_to_its_own_file():
    # every config lookup goes through endo3r.paths; a path built from __file__ breaks in an installed wheel
    pattern = re.compile(r"""(__file__|parents\[\d\]|REPO\b).*["']configs["']|=\s*["']configs["']\s*[,)]""")
    offenders = []
    for package in ("endo3r", "pipeline", "stages"):
        for py in sorted((REPO / package).rglob("*.py")):
            for n, line in enumerate(py.read_text().splitlines(), 1):
                if pattern.search(line) and py.name != "paths.py":
                    offenders.append(f"{py.relative_to(REPO)}:{n}: {line.strip()}")
    # pipeline/cli.py's `--configs-dir` default is the working directory's configs/ by design (a generic engine)
    offenders = [o for o in offenders if not o.startswith("pipeline/cli.py")]
    assert offenders == []


def test_copy_configs_makes_an_editable_copy_and_refuses_to_overwrite(tmp_path):
    dest = paths.copy_configs(tmp_path / "mine")
    want = sorted(p.relative_to(REPO / "configs") for p in (REPO / "configs").rglob("*.yaml"))
    assert sorted(p.relative_to(dest) for p in dest.rglob("*.yaml")) == want
    assert (dest / "prepare.yaml").read_bytes() == (REPO / "configs" / "prepare.yaml").read_bytes()
    with pytest.raises(ValueError, match="new or empty folder"):
        paths.copy_configs(dest)


def source_tree(dest: Path) -> Path:
    """Copy the files git would ship (tracked plus untracked-not-ignored) to `dest`: building there leaves no
    build/ or egg-info in the checkout, and nothing ignored (caches, runs) can leak into the wheel."""
    try:
        listed = subprocess.run(
            ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, capture_output=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError) as err:
        pytest.skip(f"needs a git checkout to list the source files ({err})")
    for rel in filter(None, listed.decode().split("\0")):
        src = REPO / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


@pytest.mark.slow
def test_wheel_ships_the_configs_and_runs_the_demo_from_another_folder(tmp_path):
    src = source_tree(tmp_path / "src")
    wheels, site, work = tmp_path / "wheels", tmp_path / "site", tmp_path / "elsewhere"
    work.mkdir()
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(src)], check=True)
    (wheel,) = wheels.glob("endo3r-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        shipped = {n.removeprefix("endo3r/_configs/"): zf.read(n) for n in zf.namelist() if "/_configs/" in n}
        assert "endo3r/assets/demo_tiny.pth" in zf.namelist()
    configs = {str(p.relative_to(src / "configs")): p.read_bytes() for p in (src / "configs").rglob("*") if p.is_file()}
    assert shipped == configs  # every config file, byte for byte, and nothing else
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True)

    # the venv holds the checkout as an editable install: PYTHONPATH puts the installed copy first
    env = {k: v for k, v in os.environ.items() if k not in (paths.ENV_VAR, "PYTHONPATH")}
    env.update(PYTHONPATH=str(site), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    probe = "import json, endo3r, endo3r.paths as p;print(json.dumps([endo3r.__file__, *map(str, p.configs_source())]))"
    got = subprocess.run([sys.executable, "-c", probe], cwd=work, env=env, capture_output=True, text=True, check=True)
    module_file, configs_dir, why = json.loads(got.stdout)
    assert Path(module_file).is_relative_to(site) and Path(configs_dir).is_relative_to(site) and why == "installed"

    out = work / "demo"
    run = subprocess.run(
        [sys.executable, "-m", "endo3r.cli", "demo", "frames=3", f"out={out}"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 3 and Path(summary["weights"]).is_relative_to(site)
    assert len((out / "trajectory.txt").read_text().splitlines()) == 3
