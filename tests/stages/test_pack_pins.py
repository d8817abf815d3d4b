"""Pack's clip layout and supervision flags, on hand-made upstream outputs as test_pack_short_sequences.py builds
them: the default clip step is one whole clip with its stride (no frame shared between clips), `conf` needs both
depth and `T_wc`, and `metric` needs some depth, so training never supervises what a clip has no labels for."""

from __future__ import annotations

import json
import logging
import tarfile

import numpy as np
import test_pack_short_sequences as t

from pipeline import UnitContext
from stages import pack

LOG = logging.getLogger("test_pack_pins")


def test_the_default_clip_step_is_one_whole_clip_with_its_stride():
    p = pack.Params(clip_len=4, stride=2)  # span 7; clip_step=0 means clip_len * stride = 8 (no frame shared)
    assert pack.clip_starts(23, p) == [0, 8, 16]
    frames = [set(range(s, s + 8, 2)) for s in pack.clip_starts(23, p)]
    assert not frames[0] & frames[1]


def _run(root, unit, n, p, extra_rect: dict) -> dict:
    inputs = t._inputs(root, unit, n)
    rng = np.random.default_rng(0)
    arrays = {"left": rng.integers(0, 255, (n, t.H, t.W, 3), dtype=np.uint8), **extra_rect}
    inputs["rectify"] = t._upstream(root / "x", "rectify", unit, arrays, {"n_frames": n})
    out = root / "pack" / unit
    out.mkdir(parents=True)
    return pack.run_unit(UnitContext("toy", unit, p, None, out, inputs, LOG, progress=False))


def test_conf_needs_poses_and_metric_needs_depth(tmp_path):
    p = pack.Params(clip_len=2, supervision=pack.Supervision(conf=True, flow=True, depth=True, metric=True))
    n = 4
    depth = np.full((n, t.H, t.W), 50.0, np.float32)
    pose = np.tile(np.eye(4), (n, 1, 1))
    no_depth = _run(tmp_path, "a", n, p, {})
    assert no_depth["supervision"]["metric"] is False  # nothing metric to supervise without any depth
    depth_only = _run(tmp_path, "b", n, p, {"depth_gt": depth})
    assert depth_only["supervision"]["conf"] is False and depth_only["supervision"]["metric"] is True
    both = _run(tmp_path, "c", n, p, {"depth_gt": depth, "T_wc": pose})
    assert both["supervision"]["conf"] is True
    with tarfile.open(tmp_path / "pack" / "b" / depth_only["shards"][0]["shard"]) as tar:
        meta = [json.load(tar.extractfile(m)) for m in tar.getmembers() if m.name.endswith("meta.json")]
    assert meta and all(m["supervision"]["conf"] is False for m in meta)
