"""Benchmark: the classical backends (OpenCV SGBM stereo, DIS flow) on synthetic clips with camera realism effects.

For each effect alone, the "moderate" mix (noise + vignetting + wet highlights) and all effects together, renders a
320x256 clip with exact ground truth and reports SGBM AbsRel / coverage on tissue (rectified GT) and DIS EPE on
unoccluded pixels / recall of GT occlusions by the forward-backward check. SGBM is reported with the current defaults
and with the previous ones (`sgbm_previous_*`); `sgbm_candidates` compares alternative SGBM configurations on the
clean, noise, JPEG and moderate clips. Prints one JSON line and writes
bench/results/realism.json. Run: `python bench/realism.py [--frames N] [--seed S]`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _results import write_result  # noqa: E402  (bench/ is on sys.path when a script runs)
from tqdm import tqdm  # noqa: E402

from endo3r.backends.optical_flow import make_flow_backend  # noqa: E402
from endo3r.backends.rectify import Rectifier  # noqa: E402
from endo3r.backends.stereo_depth import make_stereo_backend  # noqa: E402
from endo3r.data.synthetic import SyntheticClip, SyntheticConfig, generate  # noqa: E402

# Plausible levels for a small-sensor endoscope at video rate (one row per effect, see the README section).
NOISE = {"noise_photons": 1000.0, "read_noise_dn": 2.0}
VIGNETTING = {"vignetting": 0.5}
SPECULAR = {"specular_wet": 3.0}
BLUR = {"motion_blur_exposure_s": 0.02, "motion_blur_samples": 5}  # 1/50 s shutter at 25 fps
JPEG = {"jpeg_quality": 60}
SETTINGS = {
    "clean": {},
    "noise": NOISE,
    "vignetting": VIGNETTING,
    "specular": SPECULAR,
    "motion_blur": BLUR,
    "jpeg": JPEG,
    "moderate": {**NOISE, **VIGNETTING, **SPECULAR},
    "all": {**NOISE, **VIGNETTING, **SPECULAR, **BLUR, **JPEG},
}


# SGBM configurations compared on the stereo-relevant settings (overrides of SGBMParams). "previous" = the
# defaults before the noise work; the chosen default is "default".
SGBM_CANDIDATES = {
    "previous": {"block_size": 5, "clahe_clip": 2.0, "denoise_sigma": 0.0},
    "default": {},
    "previous+gauss1.5": {"block_size": 5, "clahe_clip": 2.0, "denoise_min_noise_dn": 0.0},
    "block9": {"block_size": 9},
    "denoise_always": {"denoise_min_noise_dn": 0.0},
    "no_lr_check": {"lr_check": "none"},
    "internal_lr_check": {"lr_check": "internal"},
    "median5": {"median_ksize": 5},
}
CANDIDATE_SETTINGS = ("clean", "noise", "jpeg", "moderate")


def stereo_metrics(clip: SyntheticClip, **sgbm_params) -> dict:
    """SGBM AbsRel, coverage on tissue pixels (rectified GT depth, pooled over frames) and CPU ms per frame."""
    rect = Rectifier(clip.stereo)
    sgbm = make_stereo_backend("sgbm", **sgbm_params)
    f, B = rect.K_rect[0, 0], rect.baseline_mm
    err, n_valid, n_tissue, cpu = [], 0, 0, 0.0
    for i in range(len(clip)):
        left, right = rect.rectify_pair(clip.left[i], clip.right[i])
        gt = rect.rectify_depth(clip.depth[i], clip.K, clip.stereo.dist_left)
        tissue = (gt > 0) & rect.valid_left & ~(rect.rectify_depth(clip.dynamic[i].astype(np.float32)) > 0)
        c0 = time.process_time()
        res = sgbm(left, right, f, B, mask=rect.valid_left)
        cpu += time.process_time() - c0
        m = res.valid & tissue
        err.append(np.abs(res.depth_mm[m] - gt[m]) / gt[m])
        n_valid += int(m.sum())
        n_tissue += int(tissue.sum())
    return {
        "sgbm_absrel": round(float(np.concatenate(err).mean()), 4),
        "sgbm_coverage": round(n_valid / n_tissue, 4),
        "sgbm_cpu_ms": round(1000 * cpu / len(clip), 1),
    }


def flow_metrics(clip: SyntheticClip) -> dict:
    """DIS EPE on unoccluded pixels and the fraction of GT occlusions its consistency check flags, over all pairs."""
    dis = make_flow_backend("dis")
    epe, caught, kept = [], [], []
    for i in range(len(clip) - 1):
        occ = clip.occlusion[i]
        pr = dis.pair(clip.left[i], clip.left[i + 1])
        epe.append(np.linalg.norm(pr.fwd - clip.flow_fwd[i], axis=-1)[~occ])
        caught.append(~pr.valid_fwd[occ])
        kept.append(pr.valid_fwd[~occ])
    return {
        "dis_epe_px": round(float(np.concatenate(epe).mean()), 4),
        "dis_occlusion_recall": round(float(np.concatenate(caught).mean()), 4),
        "dis_unoccluded_kept": round(float(np.concatenate(kept).mean()), 4),
    }


def main() -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="realism.json", help="a name under bench/results/, or a path")
    args = p.parse_args()
    cv2.setNumThreads(1)
    base = SyntheticConfig(num_frames=args.frames, width=320, height=256, seed=args.seed)
    rows, candidates = {}, {}
    t0 = time.perf_counter()
    for name, effect in tqdm(SETTINGS.items(), desc="realism settings", unit="setting"):
        clip = generate(dataclasses.replace(base, **effect))
        rows[name] = {"effect": effect, **stereo_metrics(clip), **flow_metrics(clip)}
        prev = stereo_metrics(clip, **SGBM_CANDIDATES["previous"])
        rows[name].update({f"sgbm_previous_{k[5:]}": v for k, v in prev.items()})
        if name in CANDIDATE_SETTINGS:
            for cand, overrides in SGBM_CANDIDATES.items():
                candidates.setdefault(cand, {"params": overrides})[name] = stereo_metrics(clip, **overrides)
    clean = rows["clean"]
    for row in rows.values():
        # What each setting costs relative to the clean clip (positive = worse).
        row["cost"] = {
            "sgbm_absrel": round(row["sgbm_absrel"] - clean["sgbm_absrel"], 4),
            "sgbm_coverage": round(clean["sgbm_coverage"] - row["sgbm_coverage"], 4),
            "dis_epe_px": round(row["dis_epe_px"] - clean["dis_epe_px"], 4),
            "dis_occlusion_recall": round(clean["dis_occlusion_recall"] - row["dis_occlusion_recall"], 4),
        }
    result = {
        "bench": "realism",
        "width": base.width,
        "height": base.height,
        "frames": base.num_frames,
        "seed": base.seed,
        "wall_s": round(time.perf_counter() - t0, 1),
        "settings": rows,
        "sgbm_candidates": candidates,
    }
    write_result(result, args.out)
    return result


if __name__ == "__main__":
    main()
