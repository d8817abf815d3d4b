"""`make demo`: render a synthetic endoscopic clip and reconstruct it online, on the CPU, with nothing downloaded.

The clip comes from the project's generator (exact ground truth), the network is the tiny configuration, and the
memory is the paper's `endo3r` policy with DIS flow for its uncertainty check. Without `ckpt=` the weights are
random: the run then shows the whole online loop and its outputs, not reconstruction quality. Pass a trained
tiny-config checkpoint (`ckpt=...`) to measure it; the summary compares against the generator's ground truth.

    python -m endo3r.demo [frames=24 seed=0 out=outputs/demo ckpt=...]
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from endo3r.reconstruct import ReconstructorOptions, build_reconstructor, load_model, parse_options, save_results

log = logging.getLogger("endo3r.demo")


@dataclass
class DemoConfig(ReconstructorOptions):
    """Options of `python -m endo3r.demo` (key=value); the model options are `ReconstructorOptions`."""

    frames: int = 24
    """Length of the synthetic clip."""
    seed: int = 0
    """Seed of the synthetic scene."""
    out: str = "outputs/demo"
    """Output folder (frames, depth maps, trajectory, point cloud, summary.json)."""
    model: str = "tiny"
    """Model config (configs/model/<name>.yaml)."""
    random_init: bool = True
    """Random weights unless `ckpt` is given."""


def main(argv: list[str] | None = None) -> dict:
    """Run the demo; returns the summary it writes to `<out>/summary.json`."""
    import torch

    from endo3r.backends.rectify import crop_resize
    from endo3r.data.synthetic import SyntheticConfig, generate
    from endo3r.evaluation.metrics import ate_rmse, depth_metrics, median_scale

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = parse_options(DemoConfig, list(argv or []), "endo3r.demo")
    out = Path(cfg.out)
    torch.manual_seed(cfg.seed)

    clip = generate(SyntheticConfig(num_frames=cfg.frames, seed=cfg.seed, rig="rectified"), progress=True)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(clip.left):
        cv2.imwrite(str(out / "frames" / f"{i:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))

    rec = build_reconstructor(load_model(cfg, "endo3r.demo"), cfg)
    results = rec.run(list(clip.left))
    save_results(results, out, fps=clip.fps)

    # Ground truth at the model's resolution (nearest, as the released evaluation resizes depth).
    h, w = results[0].depth.shape
    depth_gt = np.stack([crop_resize(d, (h, w), cv2.INTER_NEAREST) for d in clip.depth[: len(results)]])
    depth_pred = np.stack([r.depth for r in results])
    scale = median_scale(depth_pred, depth_gt)
    summary = {
        "frames": len(results),
        "model": cfg.model,
        "weights": cfg.ckpt or "random",
        "policy": cfg.policy,
        "depth_median_scaled": depth_metrics(depth_pred * scale, depth_gt),
        "ate_rmse_mm": ate_rmse(np.stack([r.T_wc for r in results]), clip.T_wc[: len(results)]),
        "pose_ok_frames": int(sum(r.pose_ok for r in results)),
        "memory_tokens": int(rec.policy.num_tokens),
        "config": asdict(cfg),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: summary[k] for k in ("frames", "weights", "depth_median_scaled", "ate_rmse_mm")}))
    print(f"demo outputs in {out}/: frames/, depth/, trajectory.txt, K.txt, points.ply, summary.json")
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
