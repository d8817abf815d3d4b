"""The real configs' `make prepare-data` overrides for a tiny generated synthetic dataset (shared by the tests)."""

from __future__ import annotations

from pathlib import Path


def synthetic_overrides(raw: Path, cache: Path, frames: int, width: int, height: int, *extra: str) -> list[str]:
    """`mix=synthetic` rendered into `raw` (2 sequences of `frames` frames at width x height), cached under
    `cache`, rectified at the same size; `extra` overrides last."""
    return [
        "mix=synthetic",
        f"cache_root={cache}",
        f"datasets.synthetic.source.root={raw}",
        f"datasets.synthetic.source.generate.frames={frames}",
        f"datasets.synthetic.source.generate.width={width}",
        f"datasets.synthetic.source.generate.height={height}",
        f"stages.rectify.params.width={width}",
        f"stages.rectify.params.height={height}",
        *extra,
    ]
