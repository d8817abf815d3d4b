"""bench/memory_ablation.py's core on one short held-out clip: the record's structure, finite in-range metrics, and
bookkeeping that agrees with the policies' own counts and with the generator's ground truth."""

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench" / "memory_ablation.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("memory_ablation_bench", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module through sys.modules
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def record(bench):
    return bench.run_ablation([101], 10, ["endo3r", "spann3r_small", "endo3r_median"])


def test_record_structure_and_ranges(record):
    assert record["seeds"] == [101] and record["frames"] == 10
    assert set(record["variants"]) == {"endo3r", "spann3r_small", "endo3r_median"}
    clip = record["clips"][101]
    # the grasper is in view of the default scene: some, not all, pixels are instrument
    assert 0.0 < clip["dynamic_pixel_frac_mean"] < 0.5 and clip["frames_instrument_in_view"] >= 1
    for name, v in record["variants"].items():
        m = v["per_seed"][101]
        for part in ("depth_all", "depth_static", "depth_instrument"):
            assert 0.0 <= m[part]["abs_rel"] < 1.0, (name, part, m[part])
            assert 0.0 <= m[part]["delta1"] <= 1.0, (name, part, m[part])
        # the shipped weights on a held-out clip: far better than random weights (AbsRel ~0.9, see test_demo)
        assert m["depth_all"]["abs_rel"] < 0.10 and m["depth_all"]["delta1"] > 0.90
        assert math.isfinite(m["ate_mm"]) and 0.0 <= m["ate_mm"] < clip["ate_static_camera_mm"] * 3
        assert 0 < m["memory_tokens"] and 0 <= m["long_term_tokens"] <= m["memory_tokens"]
        assert m["pose_ok_frames"] <= 10
        # one seed: the mean is that seed's value and the spread is zero
        assert v["mean"]["depth_all.abs_rel"] == pytest.approx(m["depth_all"]["abs_rel"])
        assert v["std"]["ate_mm"] == 0.0


def test_capacities_bound_the_memory(record, bench):
    tokens_per_frame = (64 // 16) * (80 // 16)
    endo = record["variants"]["endo3r"]["per_seed"][101]
    # endo3r: spatial capacity + (temporal_frames + 1) frames; 10 frames write at most 10 frames' tokens
    assert endo["memory_tokens"] <= 10 * tokens_per_frame
    small = record["variants"]["spann3r_small"]
    assert small["params"] == {"long_mem_size": bench.SMALL_CAPACITY, "work_mem_frames": 1}
    assert small["per_seed"][101]["memory_tokens"] <= bench.SMALL_CAPACITY + tokens_per_frame


def test_endo3r_attribution_against_ground_truth(record):
    a = record["variants"]["endo3r"]["per_seed"][101]["attribution"]
    for key in ("instrument_token_frac", "instrument_pixel_frac", "written_instrument_pixel_frac"):
        assert 0.0 <= a[key] <= 1.0, (key, a)
    assert 0 <= a["removed_instrument_tokens"] <= a["removed_tokens"]
    # every frame but the last (no successor) and the one before it (checked by the last frame's observe) is checked
    assert a["checked_frames"] >= 10 - 2
    assert a["admitted_frames"] + a["skipped_similar_frames"] <= 10
    # what was written is every frame's tokens: its instrument share is the clip's GT instrument share per token
    assert a["written_instrument_pixel_frac"] == pytest.approx(
        record["clips"][101]["dynamic_pixel_frac_mean"], abs=1e-6
    )
    assert "attribution" not in record["variants"]["spann3r_small"]["per_seed"][101]


def test_sampson_diagnostic_separates_the_instrument_with_exact_inputs(record):
    d = record["sampson_diagnostic"][101]
    assert set(d) == {"thresh_px", "dis_estimated", "dis_gt", "gt_estimated", "gt_gt"}
    gt = d["gt_gt"]
    # GT flow, poses and K: static tissue only breathes (sub-pixel epipolar error), the grasper moves on its own
    assert gt["static"]["median_px"] < 0.2
    if gt["instrument"]["tokens"]:
        assert gt["instrument"]["median_px"] > 5 * gt["static"]["median_px"]


def test_training_seeds_are_refused(bench):
    with pytest.raises(ValueError, match="training seed"):
        bench.render_clip(3, 2, (64, 80))


def test_token_dynamic_share_pools_patches(bench):
    dyn = np.zeros((1, 32, 32), bool)
    dyn[0, :16, :8] = True  # half of the top-left token
    share = bench.token_dynamic_share(dyn, 16)
    np.testing.assert_allclose(share, [[0.5, 0.0, 0.0, 0.0]])


def test_variant_list_keeps_the_eight_and_adds_the_rules(bench):
    from endo3r.model.memory import build_policy

    specs = bench.variant_specs()
    old = ["endo3r", "endo3r_nocheck", "endo3r_released", "spann3r"]
    assert list(specs)[:8] == old + [f"{n}_small" for n in old]
    assert specs["endo3r"] == ("endo3r", {})  # the default run (and its Sampson diagnostic) is the fixed rule
    rules = {name: params.get("sampson_rule") for name, (_, params) in specs.items() if name in bench.RULE_VARIANTS}
    assert set(rules.values()) == {"mean_3sigma", "median"}
    for name, (policy, params) in specs.items():
        assert build_policy(policy, params).params is not None, name  # every variant's params are valid


def test_median_rule_removes_about_half_and_its_attribution_adds_up(record):
    a = record["variants"]["endo3r_median"]["per_seed"][101]["attribution"]
    # the median flags half of each frame's pixels: a token goes when most of its pixels are flagged
    assert a["checked_tokens"] == a["checked_frames"] * (64 // 16) * (80 // 16)
    assert 0.2 < a["removed_tokens"] / a["checked_tokens"] < 0.8
    assert a["removed_instrument_share"] == pytest.approx(a["removed_instrument_tokens"] / a["removed_tokens"])
    assert a["checked_instrument_share"] == pytest.approx(a["checked_instrument_tokens"] / a["checked_tokens"])
    endo = record["variants"]["endo3r"]["per_seed"][101]["attribution"]
    # the same clip and weights: both runs judge the same tokens
    assert endo["checked_tokens"] == a["checked_tokens"] and endo["removed_tokens"] <= a["removed_tokens"]
