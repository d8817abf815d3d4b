"""Lightning-free nn.Modules of Endo3R: DUSt3R backbone, memory modules and policies, the online loop."""

import importlib
import importlib.util

from endo3r.model.checkpoint import LoadReport, load_checkpoint
from endo3r.model.config import DPTConfig, ModelConfig, load_model_config
from endo3r.model.dust3r import DUSt3R
from endo3r.model.endo3r import Endo3R, StepOutput, StreamState, normalize_image
from endo3r.model.memory import (
    POLICIES,
    AppendAllMemory,
    FrameState,
    MemoryPolicy,
    Spann3RMemory,
    build_policy,
    memory_attention,
    register_policy,
)

# Policies living in their own modules register themselves on import.
for _mod in ("endo3r.model.memory_endo3r",):
    if importlib.util.find_spec(_mod) is not None:
        importlib.import_module(_mod)

__all__ = [
    "POLICIES",
    "AppendAllMemory",
    "DPTConfig",
    "DUSt3R",
    "Endo3R",
    "FrameState",
    "LoadReport",
    "MemoryPolicy",
    "ModelConfig",
    "Spann3RMemory",
    "StepOutput",
    "StreamState",
    "build_policy",
    "load_checkpoint",
    "load_model_config",
    "memory_attention",
    "normalize_image",
    "register_policy",
]
