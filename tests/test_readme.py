"""The README is the front door: every make target, module, file and folder it names must exist."""

import importlib.util
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
TARGETS = set(re.findall(r"^([a-zA-Z_-]+):", (REPO / "Makefile").read_text(), flags=re.M))


def test_every_make_target_it_names_exists():
    # commands, in code spans and blocks: `make <target> ...`
    named = set(re.findall(r"`make ([a-z][a-z-]*)", README)) | set(re.findall(r"^\s*make ([a-z][a-z-]*)", README, re.M))
    assert named, "the README names no make target"
    assert sorted(named - TARGETS) == []


def test_every_module_it_runs_exists():
    modules = set(re.findall(r"python -m ([A-Za-z_][A-Za-z0-9_.]*[A-Za-z0-9_])", README))
    assert "endo3r.training.train" in modules
    missing = [m for m in sorted(modules) if importlib.util.find_spec(m) is None]
    assert missing == []


def test_every_file_and_folder_it_names_exists():
    paths = set(re.findall(r"\b((?:configs|endo3r|tests|stages|pipeline|bench)/[A-Za-z0-9_./-]*)", README))
    concrete = {p.rstrip(".") for p in paths if "<" not in p}
    assert len(concrete) > 20
    missing = sorted(p for p in concrete if not (REPO / p).exists())
    assert missing == []
