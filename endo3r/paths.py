"""Where the project's YAML configs are: the one lookup every module uses.

Three layouts exist, and the first that applies wins:

1. `ENDO3R_CONFIGS=<folder>` in the environment: that folder (e.g. a copy made with `--copy`, edited).
2. A source checkout (a clone, installed editable or run in place): the repository's top-level `configs/`, the
   folder users edit and the README / Makefile name.
3. An installed wheel (`pip install .` / `pip install git+...`): the copy shipped inside the package,
   `endo3r/_configs/` (setup.py maps the top-level `configs/` there at build time).

    python -m endo3r.paths                 # print the configs folder in use and why
    python -m endo3r.paths --copy DIR      # copy it to DIR for editing; then export ENDO3R_CONFIGS=DIR
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
from pathlib import Path

__all__ = [
    "ENV_VAR",
    "RUN_CHECKPOINTS",
    "RUN_CONFIG",
    "configs_dir",
    "configs_source",
    "resolve_configs_dir",
    "shipped_configs_dir",
    "source_checkout",
]

ENV_VAR = "ENDO3R_CONFIGS"
"""Environment variable naming a configs folder that overrides both the checkout's and the shipped one."""

PACKAGE_DIR = Path(__file__).resolve().parent
"""The imported `endo3r` package folder (a checkout's `endo3r/`, or `site-packages/endo3r/` of a wheel)."""

_PROJECT_NAME = re.compile(r'^name\s*=\s*"endo3r"\s*$', re.MULTILINE)


RUN_CONFIG = "config.yaml"
"""A training run folder's config (`run_dir/config.yaml`, written by `endo3r.training.train` and read back by the
evaluation for the run's data options)."""

RUN_CHECKPOINTS = "checkpoints"
"""A training run folder's checkpoint folder (`run_dir/checkpoints/*.ckpt`: last.ckpt and the periodic ones; Lightning's
SLURM `hpc_ckpt_<n>.ckpt` lie in `run_dir` itself)."""

RAW_ENV_VAR = "ENDO3R_RAW"
"""Environment variable the dataset yamls' `source.root` defaults read (`${oc.env:ENDO3R_RAW,data/raw}/<id>`)."""


def raw_env() -> str:
    """What ENDO3R_RAW is, for a message about a raw folder that is not there ("is unset: default data/raw")."""
    value = os.environ.get(RAW_ENV_VAR)
    return "is unset: default data/raw" if value is None else f"= {value}"


def source_checkout(package_dir: Path = PACKAGE_DIR) -> Path | None:
    """The repository root when `package_dir` sits in a source checkout of this project, else None.

    A checkout is recognised by a `pyproject.toml` naming the project `endo3r` next to the package: a bare
    `configs/` folder is not enough, since site-packages may hold some other distribution's `configs/`.

    Args:
        package_dir: the `endo3r` package folder to judge (default: the imported one).
    """
    root = Path(package_dir).resolve().parent
    pyproject = root / "pyproject.toml"
    try:
        text = pyproject.read_text(encoding="utf-8")
    except OSError:
        return None
    return root if _PROJECT_NAME.search(text) else None


def shipped_configs_dir(package_dir: Path = PACKAGE_DIR) -> Path:
    """Where a wheel carries its copy of the configs (`<package>/_configs`); it need not exist in a checkout."""
    return Path(package_dir) / "_configs"


def configs_source(package_dir: Path = PACKAGE_DIR) -> tuple[Path, str]:
    """The configs folder and which rule chose it: `"env"`, `"checkout"` or `"installed"`.

    Args:
        package_dir: the `endo3r` package folder (default: the imported one; tests pass fake layouts).

    Raises:
        ValueError: `ENDO3R_CONFIGS` is set but names no folder.
        FileNotFoundError: neither a checkout's `configs/` nor a shipped copy exists (a broken install).
    """
    override = os.environ.get(ENV_VAR, "").strip()
    if override:
        path = Path(override).expanduser().resolve()
        if not path.is_dir():
            raise ValueError(
                f"{ENV_VAR}={override!r}: expected a folder holding the configs (prepare.yaml, model/, train/, ...), "
                f"but {path} is {'a file' if path.exists() else 'missing'}; unset it to use the default configs"
            )
        return path, "env"
    root = source_checkout(package_dir)
    if root is not None and (root / "configs").is_dir():
        return root / "configs", "checkout"
    shipped = shipped_configs_dir(package_dir)
    if shipped.is_dir():
        return shipped, "installed"
    tried = [str(shipped)] if root is None else [str(root / "configs"), str(shipped)]
    raise FileNotFoundError(
        f"no configs folder found (looked for {', '.join(tried)}): the package at {package_dir} is neither a source "
        f"checkout nor a complete install; reinstall it (`pip install .` from a clone) or set {ENV_VAR}=<folder>"
    )


def configs_dir(package_dir: Path = PACKAGE_DIR) -> Path:
    """The configs folder (holding prepare.yaml, datasets/, stages/, mixes/, model/, train/), resolved now.

    Resolved on every call rather than at import, so `ENDO3R_CONFIGS` set after import still counts and a bad
    value surfaces as a command's one-line error instead of an import traceback.

    Raises:
        ValueError: `ENDO3R_CONFIGS` names no folder.
        FileNotFoundError: no configs folder in this layout.
    """
    return configs_source(package_dir)[0]


def resolve_configs_dir(given: str | Path | None) -> Path:
    """`given` as a Path, or the configs folder in use (`configs_dir`) where it is None or empty (an option left
    unset)."""
    return Path(given) if given else configs_dir()


def copy_configs(dest: str | Path) -> Path:
    """Copy the configs in use to `dest` (which must not exist yet, or be empty) and return it.

    Raises:
        ValueError: `dest` exists and is not an empty folder.
    """
    dest = Path(dest).expanduser().resolve()
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise ValueError(f"--copy {dest}: expected a new or empty folder (it would overwrite what is there)")
    src = configs_dir()
    shutil.copytree(src, dest, dirs_exist_ok=True, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


def main(argv: list[str] | None = None, prog: str = "python -m endo3r.paths") -> int:
    """Print the configs folder in use (or copy it with `--copy DIR`); returns the exit status."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--copy", metavar="DIR", help=f"copy the configs to DIR for editing (then set {ENV_VAR}=DIR)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.copy:
            dest = copy_configs(args.copy)
            print(f"copied {configs_dir()} to {dest}; use it with: export {ENV_VAR}={dest}")
            return 0
        path, why = configs_source()
    except (ValueError, FileNotFoundError) as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    reason = {"env": f"from {ENV_VAR}", "checkout": "the source checkout's", "installed": "shipped with the package"}
    print(f"{path}  ({reason[why]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
