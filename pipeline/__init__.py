"""The generic stage engine: declared stages, content-addressed cache keys, atomic resumable outputs.

It knows nothing about endoscopy; the project's registry module (configs/prepare.yaml: `registry`) provides
`STAGES: dict[str, StageSpec]` and `make_source(dataset, source_cfg) -> Source`.
"""

from pipeline.config import PrepareConfig, compose
from pipeline.runner import PrepareResult, RunOptions, prepare
from pipeline.stage import NoRuntime, Registry, Source, StageSpec, UnitContext, UpstreamUnit
from pipeline.store import atomic_write, write_json_atomic

__all__ = [
    "NoRuntime",
    "PrepareConfig",
    "PrepareResult",
    "Registry",
    "RunOptions",
    "Source",
    "StageSpec",
    "UnitContext",
    "UpstreamUnit",
    "atomic_write",
    "compose",
    "prepare",
    "write_json_atomic",
]
