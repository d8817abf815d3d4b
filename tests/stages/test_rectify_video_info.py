"""The video a segment comes from travels rectify -> pack in the units' info: rectify records
`Sequence.meta["segment_of"]` (an Endomapper segment's folder) as `info["video"]`, pack copies it, and
training's `find_pack_sources` groups a video's segments by it. A whole sequence has no `video`."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from endo3r.data.schema import Frame, Sequence
from pipeline import UnitContext, UpstreamUnit
from stages import optical_flow, pack, rectify

LOG = logging.getLogger(__name__)
W, H, N = 32, 24, 4


@dataclass
class TinyMono(Sequence):
    """`N` random-texture mono frames with a K and no pose (all a mono sequence needs to be rectified)."""

    def __len__(self) -> int:
        return N

    def _iter_frames(self):
        rng = np.random.default_rng(0)
        K = np.array([[30.0, 0.0, (W - 1) / 2], [0.0, 30.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
        for i in range(N):
            yield Frame(index=i, image=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), K=K)


def _run(module, params, runtime, out: Path, unit: str, inputs: dict) -> UpstreamUnit:
    out.mkdir(parents=True)
    info = module.run_unit(UnitContext("endomapper", unit, params, runtime, out, inputs, LOG, progress=False))
    return UpstreamUnit(out, {p.name: p for p in out.iterdir() if p.is_file()}, info)


@pytest.mark.parametrize(
    ("unit", "meta", "video"),
    [("case1_120", {"segment_of": "case1", "source_frames": [120, 121, 122, 123]}, "case1"), ("case2", {}, None)],
)
def test_segment_video_reaches_rectify_and_pack_info(tmp_path, unit, meta, video):
    seq = TinyMono(dataset="endomapper", id=unit, root=tmp_path, meta=meta)
    rect = _run(rectify, rectify.Params(width=W, height=H, fov=False), None, tmp_path / "rectify", unit, {"raw": seq})
    assert rect.info["n_frames"] == N
    assert rect.info.get("video") == video and ("video" in rect.info) == (video is not None)

    flow = _run(
        optical_flow, optical_flow.Params(), optical_flow.Runtime(), tmp_path / "optical_flow", unit, {"rectify": rect}
    )
    no_depth = UpstreamUnit(tmp_path, {}, {"backend": "none"})  # video_depth off: pack needs only its info
    packed = _run(
        pack,
        pack.Params(clip_len=2),
        None,
        tmp_path / "pack",
        unit,
        {"rectify": rect, "optical_flow": flow, "video_depth": no_depth},
    )
    assert packed.info["samples"] == N // 2  # the unit was really packed: 2 clips of 2 frames
    assert packed.info.get("video") == video and ("video" in packed.info) == (video is not None)
