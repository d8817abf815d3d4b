"""A learned backend whose weights are missing fails at planning with the prepare override that sets them (a key
that really composes) and where the weights come from."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
from omegaconf import OmegaConf

from endo3r.backends import WeightsNotFoundError
from pipeline.keys import FileHashCache, hash_param_files
from stages import optical_flow, stereo_depth, video_depth

CASES = [
    (optical_flow, "raft", "raft.weights", "download.pytorch.org"),
    (stereo_depth, "torchscript", "torchscript.weights", "torch.export"),
    (video_depth, "depth_anything_v2", "depth_anything_v2.model", "Depth-Anything-V2-Small-hf"),
    (video_depth, "video_depth_anything", "video_depth_anything.weights", "Video-Depth-Anything"),
]


@pytest.mark.parametrize(("stage", "backend", "key", "source"), CASES, ids=[c[2] for c in CASES])
def test_missing_weights_name_the_override_and_the_source(tmp_path, stage, backend, key, source):
    missing = tmp_path / "weights" / "nothing_here"
    params = OmegaConf.to_object(
        OmegaConf.merge(OmegaConf.structured(stage.Params), OmegaConf.from_dotlist([f"backend={backend}"]))
    )
    params = OmegaConf.to_object(  # the key the message names must compose into the stage's params
        OmegaConf.merge(OmegaConf.structured(params), OmegaConf.from_dotlist([f"{key}={missing}"]))
    )
    name = stage.SPEC.name
    with pytest.raises(WeightsNotFoundError) as err:
        stage.hashed_files(params)
    msg = str(err.value)
    assert f"(stages.{name}.params.{key}): " in msg and str(missing) in msg, msg
    assert source in msg and f"or choose another stages.{name}.params.backend" in msg, msg


@dataclass
class _Inner:
    weights: str = ""


@dataclass
class _Nested:
    raft: _Inner = field(default_factory=_Inner)


def test_the_engine_check_names_the_whole_dotted_param(tmp_path):
    params = _Nested(_Inner(str(tmp_path / "gone.pth")))
    cache = FileHashCache(tmp_path / "hashes.json")
    with pytest.raises(FileNotFoundError, match=r"set stages\.flow\.params\.raft\.weights=<path> or choose"):
        hash_param_files("flow", params, [params.raft.weights], cache)
