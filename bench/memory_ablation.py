"""Memory-policy ablation of the whole online loop: the shipped demo weights on held-out dynamic synthetic clips.

    nice .venv/bin/python bench/memory_ablation.py [--seeds 100,101,102,103] [--frames 64] [--small 10]
                                                  [--variants endo3r,spann3r,...] [--out memory_ablation.json]
                                                  [--model tiny] [--ckpt PATH]

Each clip is rendered as the demo renders it (`endo3r.demo`: SyntheticConfig defaults, moving grasper on,
rectified rig, 320x256, fitted to the tiny model's 80x64 by the Reconstructor) from seeds the shipped weights never
saw (they were trained on 0..11; the self-supervised bench uses 200..207). Every variant runs the real
`Reconstructor` with `endo3r/assets/demo_tiny.pth` and DIS flow, fresh per clip, and is scored against the
generator's ground truth exactly as the demo scores: one median depth scale per clip, `depth_metrics` on the stacked
frames (all valid pixels, static pixels only, instrument pixels only: GT `clip.dynamic` at the model resolution,
nearest by pixel centres), and the Sim(3) ATE of `ate_rmse`.

Memory bookkeeping read from each policy's state (nothing in a policy is changed):
- `memory_tokens`: tokens the last read would see; `long_term_tokens`: those in the long-term buffer (Spann3R: older
  than its working frames); `pruned_tokens`: tokens the capacity rule dropped over the stream (counted by wrapping
  the instance's `_prune`, which goes through unchanged).
- `endo3r` only (it stores the stream frame `frame_of` and grid cell `token_of` of each spatial token, and its
  temporal entries keep their frame): the share of memory tokens that are instrument tokens (a token whose 16x16
  patch is > 50% GT instrument pixels) and the mean instrument-pixel share of the memory's patches, against the
  same numbers over every token the network wrote (the base rate with no filtering). The uncertainty check's
  removals are recorded by wrapping the policy instance's `apply_observe` (it calls through unchanged), giving how
  many instrument / static tokens it removed. `spann3r` stores only a write counter per token and
  `endo3r_released` an addition counter, without grid cells: not attributable without changing them, so skipped.
  `removed_instrument_share` (instrument tokens among the removed ones) against `checked_instrument_share` (among
  every token the check judged) says whether a rule removes the instrument or just anything.
- `endo3r_mean3sigma*`, `endo3r_median`: the released code's adaptive Sampson rules (`RULE_VARIANTS`); only the
  tokens of frames that reach the spatial buffer are affected by any removal, so depth and ATE can move only as
  far as those few frames do.
- Sampson diagnostic (per clip, on the default `endo3r` run): the per-token mean Sampson distance (px) that the
  check computes (`token_sampson`, DIS flow, estimated `T_wc` and `K`), for instrument vs static tokens, against
  the threshold `sampson_thresh_px`; and the same with GT flow and/or GT cameras (`T_wc`, `K`), to tell whether
  the check could separate the instrument at all at this resolution and which input loses it.

`--model` / `--ckpt` swap the network (defaults: `tiny` and the shipped weights, the committed record): e.g.
`--model tiny160 --ckpt runs/synthetic/demo160/weights.pth --out memory_ablation_160.json` runs everything at
160x128 with the weights of configs/train/demo160.yaml (clips and ground truth follow the model's img_size).

Prints one JSON line and writes bench/results/memory_ablation.json (or `--out`).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from _results import repo_relative, write_result  # noqa: E402

from endo3r.backends.rectify import DEPTH_NEAREST, crop_intrinsics, crop_resize  # noqa: E402
from endo3r.data.synthetic import SyntheticConfig, generate  # noqa: E402
from endo3r.evaluation.metrics import ate_rmse, depth_metrics, median_scale  # noqa: E402
from endo3r.model.endo3r import Endo3R  # noqa: E402
from endo3r.model.memory import Spann3RMemory  # noqa: E402
from endo3r.model.memory_endo3r import Endo3RMemory, Endo3RReleasedMemory, pool_tokens, token_sampson  # noqa: E402
from endo3r.options import ReconstructorOptions, build_reconstructor, load_model  # noqa: E402

log = logging.getLogger("bench.memory_ablation")

TRAIN_SEEDS = set(range(0, 12)) | set(range(200, 208))
"""Seeds the shipped weights were trained on (0..11) or the self-supervised bench fine-tunes on (200..207)."""
DEFAULT_SEEDS = (100, 101, 102, 103)
"""Held-out clips of the full run."""
SMALL_CAPACITY = 10
"""Long-term capacity (tokens) of the `_small` variants: half of one 80x64 frame's 20 tokens. The similarity gates
of every policy admit only one to a few frames of a 64-frame clip to the long-term buffer with these weights
(measured: `attribution.admitted_frames`, `pruned_tokens`), so anything of a frame or more would never prune."""
INSTRUMENT_TOKEN = 0.5
"""A token counts as an instrument token when more than this share of its patch's pixels is GT instrument."""


RULE_VARIANTS: dict[str, tuple[str, dict]] = {
    "endo3r_mean3sigma": ("endo3r", {"sampson_rule": "mean_3sigma"}),
    "endo3r_mean3sigma_px": ("endo3r", {"sampson_rule": "mean_3sigma", "sampson_squared": False}),
    "endo3r_mean3sigma_floor": ("endo3r", {"sampson_rule": "mean_3sigma", "sampson_floor_px": 0.25}),
    "endo3r_median": ("endo3r", {"sampson_rule": "median"}),
}
"""The released code's adaptive Sampson rules (`Endo3RMemory.Params.sampson_rule`) at the default capacity:
mean + 3 std of the per-pixel squared distance (the released kornia call), the same on the distance in px, the
squared one with a 0.25 px floor (about the DIS noise on static tokens here: their p90 is 0.17-0.33 px in
`sampson_diagnostic`), and the median (removes about half of everything by construction; for comparison)."""


def variant_specs(small: int = SMALL_CAPACITY) -> dict[str, tuple[str, dict]]:
    """Variant name -> (policy name, policy params). `_small`: the long-term capacity field of each policy at
    `small` tokens; Spann3R also gets `work_mem_frames=1`, because its long-term part is only the tokens older
    than the working frames and it writes too few frames for a 5-frame working memory ever to age any out."""
    base = {
        "endo3r": ("endo3r", {}),
        "endo3r_nocheck": ("endo3r", {"uncertainty_check": False}),
        "endo3r_released": ("endo3r_released", {}),
        "spann3r": ("spann3r", {}),
    }
    caps = {
        "endo3r": {"spatial_capacity": small},
        "endo3r_nocheck": {"spatial_capacity": small},
        "endo3r_released": {"long_term_size": small},
        "spann3r": {"long_mem_size": small, "work_mem_frames": 1},
    }
    out = dict(base)
    for name, (policy, params) in base.items():
        out[f"{name}_small"] = (policy, {**params, **caps[name]})
    out.update(RULE_VARIANTS)
    return out


@dataclass
class EvalClip:
    """One held-out clip and its ground truth at the model resolution (T frames, H x W)."""

    seed: int
    """Seed of the synthetic scene."""
    images: list[np.ndarray]
    """T RGB uint8 frames as rendered (the Reconstructor fits them to the model)."""
    depth_gt: np.ndarray
    """(T, H, W) float32 GT z-depth, mm (`DEPTH_NEAREST` resize)."""
    dynamic: np.ndarray
    """(T, H, W) bool GT instrument pixels (`DEPTH_NEAREST` resize)."""
    T_wc_gt: np.ndarray
    """(T, 4, 4) GT camera-to-world."""
    K_gt: np.ndarray
    """(3, 3) GT intrinsics at (H, W)."""
    flow_gt: np.ndarray
    """(T-1, H, W, 2) GT forward flow at (H, W), px."""
    flow_valid: np.ndarray
    """(T-1, H, W) bool, GT flow not occluded."""


def render_clip(seed: int, frames: int, size_hw: tuple[int, int]) -> EvalClip:
    """Render a clip as the demo does and bring its ground truth to `size_hw` by `DEPTH_NEAREST`, as the demo's depth.

    Nearest by pixel centres, so each GT pixel sits where the Reconstructor's INTER_AREA image pixel looks (plain
    INTER_NEAREST reads (s - 1) / 2 source px up-left of it) and depth, masks and flow are never blended across edges.
    """
    if seed in TRAIN_SEEDS:
        raise ValueError(f"seed {seed} is a training seed of the demo weights or the selfsup bench; use >= 100")
    clip = generate(SyntheticConfig(num_frames=frames, seed=seed, rig="rectified"), progress=False)
    h, w = size_hw
    src_h, src_w = clip.depth.shape[1:]

    def near(a: np.ndarray) -> np.ndarray:
        return crop_resize(a, size_hw, DEPTH_NEAREST)

    # crop_resize only centre-crops and scales, so flow vectors scale by the resize factor of the crop
    crop_w = src_w if src_h * w >= src_w * h else round(src_h * w / h)
    s = w / crop_w
    return EvalClip(
        seed=seed,
        images=list(clip.left),
        depth_gt=np.stack([near(d) for d in clip.depth]),
        dynamic=np.stack([near(d.astype(np.uint8)) for d in clip.dynamic]).astype(bool),
        T_wc_gt=clip.T_wc,
        K_gt=crop_intrinsics(clip.K, (src_w, src_h), (w, h)),
        flow_gt=np.stack([near(f) * s for f in clip.flow_fwd]).astype(np.float32),
        flow_valid=~np.stack([near(o.astype(np.uint8)) for o in clip.occlusion]).astype(bool),
    )


def token_dynamic_share(dynamic: np.ndarray, patch: int) -> np.ndarray:
    """(T, N) share of GT instrument pixels in each patch x patch token of each frame."""
    share, _ = pool_tokens(torch.from_numpy(dynamic.astype(np.float32)), patch)
    return share.numpy()


def _depth_summary(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None) -> dict[str, float]:
    m = depth_metrics(pred, gt, mask)
    return {"abs_rel": m["abs_rel"], "delta1": m["delta1"]}


def _record_removals(policy: Endo3RMemory) -> dict[int, np.ndarray]:
    """Wrap the instance's `apply_observe` to keep each check's removal mask by frame (the call goes through)."""
    removed: dict[int, np.ndarray] = {}
    original = policy.apply_observe

    def apply_observe(frame, result):
        if result is not None and result.remove is not None:
            removed[result.index] = result.remove[0].cpu().numpy().astype(bool)
        return original(frame, result)

    policy.apply_observe = apply_observe  # instance attribute: shadows the method for this stream only
    return removed


def _endo3r_attribution(policy: Endo3RMemory, share: np.ndarray, removed: dict[int, np.ndarray]) -> dict:
    """Instrument share of the memory's tokens (temporal entries whole, spatial ones by frame_of / token_of)."""
    frames, cells = [], []
    for e in policy.temporal:
        frames.append(np.full(e.key.shape[1], e.frame.index))
        cells.append(np.arange(e.key.shape[1]))
    if policy.keys is not None and policy.keys.shape[1] > 0:
        alive = policy.alive.any(0).cpu().numpy()
        frames.append(policy.frame_of.cpu().numpy()[alive])
        cells.append(policy.token_of.cpu().numpy()[alive])
    f, c = np.concatenate(frames), np.concatenate(cells)
    mem = np.nan_to_num(share[f, c])
    spatial = len(f) - sum(e.key.shape[1] for e in policy.temporal)
    mem_sp = mem[len(mem) - spatial :] if spatial else np.zeros(0)
    # removals: a removed token is an instrument token or a static one by the same patch rule
    rem_dyn = sum(int((m & (np.nan_to_num(share[i]) > INSTRUMENT_TOKEN)).sum()) for i, m in removed.items())
    rem_all = sum(int(m.sum()) for m in removed.values())
    checked_dyn = sum(int((np.nan_to_num(share[i]) > INSTRUMENT_TOKEN).sum()) for i in removed)
    checked_all = sum(m.size for m in removed.values())
    return {
        "instrument_token_frac": float((mem > INSTRUMENT_TOKEN).mean()),
        "instrument_pixel_frac": float(mem.mean()),
        "spatial_instrument_token_frac": float((mem_sp > INSTRUMENT_TOKEN).mean()) if spatial else float("nan"),
        "written_instrument_token_frac": float((np.nan_to_num(share) > INSTRUMENT_TOKEN).mean()),
        "written_instrument_pixel_frac": float(np.nan_to_num(share).mean()),
        "checked_frames": len(removed),
        "removed_tokens": rem_all,
        "removed_instrument_tokens": rem_dyn,
        "checked_instrument_tokens": checked_dyn,
        "checked_tokens": checked_all,
        # the instrument share of what the check removed, against its share of what it judged (the base rate)
        "removed_instrument_share": rem_dyn / rem_all if rem_all else float("nan"),
        "checked_instrument_share": checked_dyn / checked_all if checked_all else float("nan"),
        "admitted_frames": int(policy.stats["admitted_frames"]),
        "skipped_similar_frames": int(policy.stats["skipped_similar"]),
    }


def _count_pruning(policy) -> dict[str, int]:
    """Wrap the instance's `_prune` (every bounded policy calls it after each long-term addition) to count the
    tokens it drops; the call goes through unchanged."""
    counter = {"pruned_tokens": 0, "prune_calls_that_pruned": 0}
    original = policy._prune  # noqa: SLF001  (read-only instrumentation)

    def _prune():
        before = 0 if policy.keys is None else policy.keys.shape[1]
        original()
        dropped = before - (0 if policy.keys is None else policy.keys.shape[1])
        counter["pruned_tokens"] += dropped
        counter["prune_calls_that_pruned"] += int(dropped > 0)

    policy._prune = _prune  # noqa: SLF001
    return counter


def _long_term_tokens(policy) -> int:
    """Tokens in a policy's long-term buffer now (Spann3R: those older than its working frames)."""
    if isinstance(policy, Endo3RMemory):
        return policy.num_spatial_tokens
    if isinstance(policy, Endo3RReleasedMemory):
        return 0 if policy.keys is None else policy.keys.shape[1]
    if isinstance(policy, Spann3RMemory):
        if policy.frame_of is None:
            return 0
        return int((policy.frame_of < policy.n_written - policy.params.work_mem_frames).sum())
    raise ValueError(f"no long-term bookkeeping for policy {type(policy).__name__}")


def sampson_diagnostic(clip: EvalClip, results: list, thresh_px: float, patch: int) -> dict:
    """Per-token Sampson distance (px) of instrument vs static tokens for each source of flow and cameras.

    `dis_estimated` is what the `endo3r` check computes online (DIS flow, the Reconstructor's `T_wc` and `K`);
    `gt_gt` uses the generator's flow, `T_wc` and `K` (an exact front end); the two mixed ones tell which of the
    flow or the cameras loses the instrument's epipolar violation.
    """
    from endo3r.backends.optical_flow import make_flow_backend

    flow_fn = make_flow_backend("dis")
    share = token_dynamic_share(clip.dynamic, patch)
    rows: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for t in range(len(results) - 1):
        r0, r1 = results[t], results[t + 1]
        flows = {
            "dis": (torch.from_numpy(np.asarray(flow_fn(r0.image, r1.image), np.float32))[None], None),
            "gt": (torch.from_numpy(clip.flow_gt[t])[None], torch.from_numpy(clip.flow_valid[t])[None]),
        }
        cams = {
            "estimated": (r0.T_wc, r1.T_wc, r0.K),
            "gt": (clip.T_wc_gt[t], clip.T_wc_gt[t + 1], clip.K_gt),
        }
        for fname, (flow, valid) in flows.items():
            for cname, (T0, T1, K) in cams.items():
                d, _ = token_sampson(
                    flow, *(torch.from_numpy(np.asarray(x))[None] for x in (T0, T1, K)), patch=patch, valid=valid
                )
                rows.setdefault(f"{fname}_{cname}", []).append((d[0].numpy(), share[t]))
    out: dict = {"thresh_px": thresh_px}
    for name, parts in rows.items():
        d = np.concatenate([r[0] for r in parts])
        s = np.concatenate([r[1] for r in parts])
        ok = np.isfinite(d)
        entry = {}
        for kind, sel in (("instrument", ok & (s > INSTRUMENT_TOKEN)), ("static", ok & (s == 0))):
            v = d[sel]
            entry[kind] = {
                "tokens": int(sel.sum()),
                "median_px": float(np.median(v)) if v.size else float("nan"),
                "p90_px": float(np.percentile(v, 90)) if v.size else float("nan"),
                "frac_over_thresh": float((v > thresh_px).mean()) if v.size else float("nan"),
            }
        out[name] = entry
    return out


def run_variant(
    model: Endo3R, ckpt: str, clip: EvalClip, policy: str, params: dict, model_name: str = "tiny"
) -> tuple[dict, list]:
    """One clip through a fresh `Reconstructor` with `policy`; returns its metrics and the frame results."""
    opts = ReconstructorOptions(ckpt=ckpt, model=model_name, policy=policy, policy_params=dict(params))
    rec = build_reconstructor(model, opts)
    removed = _record_removals(rec.policy) if isinstance(rec.policy, Endo3RMemory) else None
    pruning = _count_pruning(rec.policy)
    results = list(rec.stream(clip.images))
    n = len(results)
    depth_pred = np.stack([r.depth for r in results])
    gt, dyn = clip.depth_gt[:n], clip.dynamic[:n]
    pred = depth_pred * median_scale(depth_pred, gt)
    out = {
        "depth_all": _depth_summary(pred, gt, None),
        "depth_static": _depth_summary(pred, gt, ~dyn),
        "depth_instrument": _depth_summary(pred, gt, dyn),
        "ate_mm": ate_rmse(np.stack([r.T_wc for r in results]), clip.T_wc_gt[:n]),
        "pose_ok_frames": int(sum(r.pose_ok for r in results)),
        "memory_tokens": int(rec.policy.num_tokens),
        "long_term_tokens": _long_term_tokens(rec.policy),
        **pruning,
    }
    if removed is not None:
        out["attribution"] = _endo3r_attribution(rec.policy, token_dynamic_share(dyn, model.cfg.patch_size), removed)
    return out, results


def _flatten(d: dict, prefix: str = "") -> dict[str, float]:
    flat = {}
    for k, v in d.items():
        if isinstance(v, dict):
            flat.update(_flatten(v, f"{prefix}{k}."))
        elif isinstance(v, int | float):
            flat[f"{prefix}{k}"] = float(v)
    return flat


def _aggregate(per_seed: dict[int, dict]) -> tuple[dict, dict]:
    """Mean and (population) standard deviation over seeds of every numeric metric (dotted keys)."""
    flat = [_flatten(m) for m in per_seed.values()]
    mean, std = {}, {}
    for k in flat[0]:
        v = np.array([f.get(k, np.nan) for f in flat])
        finite = np.isfinite(v)
        # a metric with no valid value on any seed stays NaN rather than warning
        mean[k] = float(v[finite].mean()) if finite.any() else float("nan")
        std[k] = float(v[finite].std()) if finite.any() else float("nan")
    return mean, std


PAIRED_METRICS = ("depth_all.abs_rel", "depth_static.abs_rel", "depth_instrument.abs_rel", "ate_mm")
"""Metrics whose per-seed difference to the default `endo3r` run is reported (same clip, so the clip's own
difficulty cancels)."""


def _paired(per_seed: dict[int, dict], base: dict[int, dict]) -> dict[str, dict[str, float]]:
    """Per-seed difference (variant - endo3r) of `PAIRED_METRICS`: mean, std, min and max over seeds."""
    out = {}
    for key in PAIRED_METRICS:
        d = np.array([_flatten(per_seed[s])[key] - _flatten(base[s])[key] for s in per_seed])
        out[key] = {"mean": float(d.mean()), "std": float(d.std()), "min": float(d.min()), "max": float(d.max())}
    return out


def run_ablation(
    seeds: list[int],
    frames: int,
    variants: list[str] | None = None,
    small: int = SMALL_CAPACITY,
    model_name: str = "tiny",
    ckpt: str | None = None,
) -> dict:
    """The bench's core: every variant on every clip; returns the record (without the environment).

    Args:
        seeds: held-out scene seeds (not 0..11 nor 200..207).
        frames: clip length T.
        variants: names from `variant_specs` (None: all of them).
        small: long-term capacity of the `_small` variants (tokens).
        model_name: model config (configs/model/<name>.yaml); its img_size sets the clips' resolution.
        ckpt: weights for `model_name` (None: the shipped demo weights, which fit `tiny`).
    """
    from endo3r.demo import DemoConfig, resolve_weights

    specs = variant_specs(small)
    names = list(specs) if variants is None else list(variants)
    unknown = sorted(set(names) - set(specs))
    if unknown:
        raise ValueError(f"--variants: unknown {unknown}; valid: {sorted(specs)}")
    cfg = resolve_weights(DemoConfig(model=model_name, ckpt=ckpt))
    model = load_model(cfg, "bench.memory_ablation")
    size_hw = tuple(model.cfg.img_size)
    per: dict[str, dict[int, dict]] = {n: {} for n in names}
    clips_info, diagnostic = {}, {}
    t0 = time.perf_counter()
    for seed in seeds:
        clip = render_clip(seed, frames, size_hw)
        frac = clip.dynamic.reshape(len(clip.images), -1).mean(1)
        clips_info[seed] = {
            "dynamic_pixel_frac_mean": float(frac.mean()),
            "dynamic_pixel_frac_min": float(frac.min()),
            "dynamic_pixel_frac_max": float(frac.max()),
            "frames_instrument_in_view": int((frac > 0.01).sum()),
            "ate_static_camera_mm": float(
                np.sqrt(((clip.T_wc_gt[:, :3, 3] - clip.T_wc_gt[:, :3, 3].mean(0)) ** 2).sum(1).mean())
            ),
        }
        for name in tqdm(names, desc=f"seed {seed}", unit="variant"):
            policy, params = specs[name]
            torch.manual_seed(seed)
            metrics, results = run_variant(model, cfg.ckpt, clip, policy, params, model_name)
            per[name][seed] = metrics
            if policy == "endo3r" and not params and seed not in diagnostic:
                thresh = Endo3RMemory.Params().sampson_thresh_px
                diagnostic[seed] = sampson_diagnostic(clip, results, thresh, model.cfg.patch_size)
    out_variants = {}
    for name in names:
        mean, std = _aggregate(per[name])
        policy, params = specs[name]
        out_variants[name] = {"policy": policy, "params": params, "mean": mean, "std": std, "per_seed": per[name]}
        if "endo3r" in per and name != "endo3r":
            out_variants[name]["paired_vs_endo3r"] = _paired(per[name], per["endo3r"])
    return {
        "bench": "memory_ablation",
        "weights": repo_relative(cfg.ckpt),
        "model": model_name,
        "principal_point": model.cfg.principal_point,  # the weights' own (their checkpoint's record)
        "seeds": list(seeds),
        "frames": frames,
        "size_hw": list(size_hw),
        "flow": "dis",
        "small_capacity_tokens": small,
        "instrument_token_rule": f"patch share of GT instrument pixels > {INSTRUMENT_TOKEN}",
        "clips": clips_info,
        "variants": out_variants,
        "sampson_diagnostic": diagnostic,
        "wall_s": time.perf_counter() - t0,
    }


def main(argv: list[str] | None = None) -> dict:
    """CLI entry: run the ablation and write bench/results/memory_ablation.json."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)), help="comma-separated held-out seeds")
    p.add_argument("--frames", type=int, default=64, help="clip length")
    p.add_argument("--small", type=int, default=SMALL_CAPACITY, help="long-term capacity of the _small variants")
    p.add_argument("--variants", default="", help="comma-separated subset of the variants (default: all)")
    p.add_argument("--out", default="memory_ablation.json", help="result file (name under bench/results/ or path)")
    p.add_argument("--model", default="tiny", help="model config (configs/model/<name>.yaml); sets the resolution")
    p.add_argument("--ckpt", default=None, help="weights for --model (default: the shipped demo weights)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    variants = [v for v in args.variants.split(",") if v] or None
    record = run_ablation(seeds, args.frames, variants, args.small, args.model, args.ckpt)
    record["command"] = "nice .venv/bin/python bench/memory_ablation.py " + " ".join(argv or sys.argv[1:])
    write_result(record, args.out)
    return record


if __name__ == "__main__":
    main()
