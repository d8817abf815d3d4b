"""Packaging glue that pyproject.toml cannot express (all metadata lives there).

The wheel must carry the YAML configs, but they stay at the repository's top level (`configs/`, the folder users
edit and the README / Makefile name). Mapping an extra package `endo3r._configs` onto that folder ships them as
package data inside `endo3r/`, where `endo3r.paths.configs_dir()` finds them in an installed wheel; pyproject's
`packages.find` cannot add a package whose folder lies outside its parent's, hence this file.
"""

from setuptools import find_namespace_packages, setup

CODE = find_namespace_packages(include=["pipeline*", "stages*", "endo3r*"], exclude=["*.__pycache__"])
# configs/ and each of its sub-folders become (data-only) packages: setuptools warns about data in sub-folders
# that are not listed as packages and means to stop shipping it
CONFIGS = ["endo3r._configs", *(f"endo3r._configs.{p}" for p in find_namespace_packages(where="configs"))]

setup(
    packages=[*CODE, *CONFIGS],
    package_dir={"endo3r._configs": "configs"},
    package_data={
        "endo3r": ["assets/*.pth"],  # the demo's trained tiny-model weights (python -m endo3r.demo_train rebuilds them)
        **{name: ["*.yaml"] for name in CONFIGS},
    },
)
