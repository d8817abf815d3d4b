"""bench/memory_ablation.py brings the clip's ground truth to the model's grid by pixel centres, where the
Reconstructor's INTER_AREA image pixel looks (320x256 -> 80x64: pixel u covers source pixels 4u..4u+3)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np

from endo3r.data.synthetic import SyntheticConfig, generate

BENCH = Path(__file__).resolve().parents[1] / "bench" / "memory_ablation.py"


def test_render_clip_reads_ground_truth_at_pixel_centres():
    spec = importlib.util.spec_from_file_location("memory_ablation_grid", BENCH)
    bench = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench  # dataclasses resolve their module through sys.modules
    try:
        spec.loader.exec_module(bench)
        ev = bench.render_clip(101, 2, (64, 80))
    finally:
        sys.modules.pop(spec.name, None)
    clip = generate(SyntheticConfig(num_frames=2, seed=101, rig="rectified"), progress=False)
    assert clip.depth.shape[1:] == (256, 320)  # same aspect: no crop, a pure 4x downscale
    # nearest by centres reads source pixel floor((u + 0.5) * 4) = 4u + 2; plain INTER_NEAREST would read 4u
    np.testing.assert_array_equal(ev.depth_gt, clip.depth[:, 2::4, 2::4])
    np.testing.assert_array_equal(ev.dynamic, clip.dynamic[:, 2::4, 2::4])
    np.testing.assert_array_equal(ev.flow_valid, ~clip.occlusion[:, 2::4, 2::4])
    np.testing.assert_allclose(ev.flow_gt, clip.flow_fwd[:, 2::4, 2::4] / 4, rtol=1e-6)
