"""`make demo`: render a synthetic endoscopic clip and reconstruct it online, on the CPU, with nothing downloaded.

The clip comes from the project's generator (exact ground truth), the network is the tiny configuration, and the
memory is the paper's `endo3r` policy with DIS flow for its uncertainty check. The weights are the shipped tiny
checkpoint `endo3r/assets/demo_tiny.pth` (Spann3R's layout, `{'model': state_dict}`), trained from random init on
synthetic clips of seeds 0..11 only; the demo's default scene (seed 100) is held out. `ckpt=...` runs other
weights (of the model config they record, else of the one their shapes fit: a CPU-sized one such as tiny160), and
`random_init=true` random tiny weights (the plumbing only). The summary compares the depth
(after one median scale per clip) and the trajectory (Sim(3)-aligned ATE) against the generator's ground truth, and
gives `ate_static_mm`, the ATE of a camera that never moves, as the scale of a meaningless trajectory; its
`environment` (`endo3r.provenance`: code revision, software, machine) says what produced the numbers.

    python -m endo3r.demo [frames=24 seed=100 ckpt=... random_init=false out=...]

`out=` defaults to outputs/demo for the shipped weights and to outputs/demo_<label> for any other `ckpt` (label: the
training run's `<exp>` for runs/<mix>/<exp>/checkpoints/last.ckpt, else the file's stem) or for random_init=true
(`outputs/demo_random-init`), so outputs/demo stays the shipped weights' reference result.

Regenerate the shipped weights (about 10 minutes on one CPU core; prepares the shards of configs/train/demo.yaml,
trains `exp=demo` into runs/synthetic/demo and exports its last.ckpt):

    python -m endo3r.demo_train
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from endo3r.cli import next_command
from endo3r.export.writer import output_names, save_results
from endo3r.options import (
    ReconstructorOptions,
    build_reconstructor,
    check_seed,
    load_network,
    parse_options,
    run_cli,
)

log = logging.getLogger("endo3r.demo")

REGENERATE = "python -m endo3r.demo_train"
"""The command that rebuilds the shipped demo weights."""


def demo_weights_path() -> Path:
    """Path of the shipped tiny-model checkpoint (package data `endo3r/assets/demo_tiny.pth`)."""
    return Path(str(resources.files("endo3r") / "assets" / "demo_tiny.pth"))


@dataclass
class DemoConfig(ReconstructorOptions):
    """Options of `python -m endo3r.demo` (key=value); the model options are `ReconstructorOptions`."""

    frames: int = 24
    """Length of the synthetic clip."""
    seed: int = 100
    """Seed of the synthetic scene (the shipped weights were trained on seeds 0..11), and of the random weights
    with random_init=true; 0..2**64-1."""
    out: str | None = None
    """Output folder (frames, depth maps, trajectory, point cloud, summary.json); null = outputs/demo for the shipped
    weights, outputs/demo_<label> for other ones (the run's `<exp>` or the file's stem; `random-init`), so that
    trying a checkpoint keeps the shipped weights' reference result."""
    model: str | None = None
    """Model config (configs/model/<name>.yaml or a YAML path); null = the one the checkpoint records (the shipped
    weights record tiny), else the one its weights fit, and tiny for random_init=true."""
    random_init: bool = False
    """Random weights (of `model`) instead of a checkpoint; not with `ckpt`."""
    ckpt: str | None = None
    """Checkpoint of a model small enough for the CPU (tiny, tiny160); null = the shipped
    endo3r/assets/demo_tiny.pth."""
    realism: dict = field(default_factory=dict)
    """Camera realism of the clip (`endo3r.data.synthetic.REALISM_FIELDS`), e.g. realism.fov_radius=0.9 for a
    scope's image circle (the summary then scores the detected field of view against the true one)."""


def resolve_weights(cfg: DemoConfig) -> DemoConfig:
    """The options `load_network` gets: random weights of `model` (tiny when unset), else `ckpt` or the shipped
    file (a `ckpt` given with random_init=true goes on, for `load_network` to refuse the pair).

    Raises:
        FileNotFoundError: the shipped checkpoint is missing (the message gives the command that rebuilds it).
    """
    if cfg.random_init:
        # the demo's clip and CPU are the tiny model's: load_network's own default is the full ViT-L
        return replace(cfg, model=cfg.model or "tiny")
    if cfg.ckpt is not None:
        return cfg
    path = demo_weights_path()
    if not path.is_file():
        raise FileNotFoundError(
            f"the demo's tiny checkpoint {path} is missing; rebuild it with `{REGENERATE}` "
            "or run random weights with random_init=true"
        )
    return replace(cfg, ckpt=str(path))


DEFAULT_OUT = "outputs/demo"
"""The shipped weights' output folder."""


def resolve_out(cfg: DemoConfig) -> DemoConfig:
    """`cfg` with `out` set: as given, else `DEFAULT_OUT` for the shipped weights and `outputs/demo_<label>` for
    other weights (`endo3r.evaluation.labels.checkpoint_label`: a run's `<exp>`, a file's stem, `random-init`)."""
    from endo3r.evaluation.labels import checkpoint_label, folder_name, is_same_file

    if cfg.out is not None:
        return cfg
    if not cfg.random_init and (cfg.ckpt is None or is_same_file(cfg.ckpt, demo_weights_path())):
        return replace(cfg, out=DEFAULT_OUT)
    label = checkpoint_label(None if cfg.random_init else cfg.ckpt)
    return replace(cfg, out=f"{DEFAULT_OUT}_{folder_name(label)}")


def _write_summary(cfg: DemoConfig, clip, results: list, rec, folder: Path) -> tuple[dict, bool]:
    """Write the input frames (frames/), summary.json and, with matplotlib, trajectory.png into `folder`; returns
    the summary and whether the figure was written."""
    from endo3r.backends.rectify import DEPTH_NEAREST, crop_resize
    from endo3r.evaluation.metrics import ate_rmse, depth_metrics, median_scale
    from endo3r.provenance import provenance

    (folder / "frames").mkdir()
    for i, img in enumerate(clip.left):
        cv2.imwrite(str(folder / "frames" / f"{i:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    # Ground truth on the prediction's grid, cropped and resized as the input image was: nearest by pixel centres,
    # so each GT pixel is the one the predicted pixel looks at and no depth is blended across an edge (the
    # evaluation's protocols on the prediction's grid do the same).
    h, w = results[0].depth.shape
    depth_gt = np.stack([crop_resize(d, (h, w), DEPTH_NEAREST) for d in clip.depth[: len(results)]])
    depth_pred = np.stack([r.depth for r in results])
    scale = median_scale(depth_pred, depth_gt)
    T_wc_gt = clip.T_wc[: len(results)]
    # A camera that never moves aligns (Sim(3)) to the mean GT centre: its ATE is the trajectory's own spread.
    centres = T_wc_gt[:, :3, 3]
    summary = {
        "frames": len(results),
        "model": cfg.model,  # null: the checkpoint's own config, given below
        "model_config": rec.model.cfg.to_dict(),
        "weights": cfg.ckpt or "random",
        "policy": cfg.policy,
        "depth_median_scaled": depth_metrics(depth_pred * scale, depth_gt),
        "ate_rmse_mm": ate_rmse(np.stack([r.T_wc for r in results]), T_wc_gt),
        "ate_static_mm": float(np.sqrt(((centres - centres.mean(0)) ** 2).sum(1).mean())),
        "pose_ok_frames": int(sum(r.pose_ok for r in results)),
        "memory_tokens": int(rec.policy.num_tokens),
        "config": asdict(cfg),
        # the code revision and software beside the numbers, under the name the bench records use for it
        "environment": provenance(cfg.device),
    }
    if clip.fov_mask is not None and results[-1].fov is not None:
        truth = crop_resize(clip.fov_mask.astype(np.uint8), (h, w), DEPTH_NEAREST) > 0
        found = results[-1].fov
        summary["fov_iou"] = float((found & truth).sum() / max((found | truth).sum(), 1))
    (folder / "summary.json").write_text(json.dumps(summary, indent=2))
    from endo3r.export.plot import plot_trajectory

    ate, static = summary["ate_rmse_mm"], summary["ate_static_mm"]
    title = f"demo seed {cfg.seed}: ATE {ate:.2f} mm (a static camera: {static:.2f} mm)"
    try:
        plot_trajectory(np.stack([r.T_wc for r in results]), folder / "trajectory.png", T_wc_gt, title=title)
    except ImportError as err:  # the figure is optional (matplotlib: the viz extra)
        log.info("%s; no trajectory.png", err)
        return summary, False
    return summary, True


def main(argv: list[str] | None = None, prog: str = "endo3r.demo") -> dict:
    """Run the demo; returns the summary it writes to `<out>/summary.json`. `prog` is the command as its --help,
    option and checkpoint errors name it (`endo3r demo` from the front end); its own checks name the module, a name
    the front end drops from their printed line (`endo3r.cli.error_line`)."""
    import torch

    from endo3r.data.synthetic import REALISM_FIELDS, SyntheticConfig, generate

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    given = parse_options(DemoConfig, list(argv or []), prog)
    cfg = resolve_weights(resolve_out(given))
    if given.out is None and cfg.out != DEFAULT_OUT:
        weights = "random weights" if cfg.random_init else f"ckpt={cfg.ckpt}"
        print(f"{weights}: writing to {cfg.out}/ ({DEFAULT_OUT}/ keeps the shipped weights' result; out=... to choose)")
    if cfg.frames < 3:  # the summary's Sim(3) trajectory alignment needs 3 cameras; fail before any rendering
        raise ValueError(f"endo3r.demo: frames={cfg.frames}: expected at least 3 (the trajectory is scored by Sim(3))")
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():  # before the model loads and the clip renders
        raise ValueError(f"endo3r.demo: out={out}: is a file, expected a folder (new or a previous demo's)")
    bad = sorted(set(cfg.realism) - set(REALISM_FIELDS))
    if bad:
        raise ValueError(f"endo3r.demo: unknown realism key(s) {bad}; valid: {list(REALISM_FIELDS)}")
    check_seed(cfg.seed, prog)  # here, before the model loads: the scene takes the same seed
    try:  # checked here, before the model loads: the clip is rendered after it
        scene = SyntheticConfig(num_frames=cfg.frames, seed=cfg.seed, rig="rectified", **cfg.realism)
    except ValueError as err:
        raise ValueError(f"endo3r.demo: {err} (the clip's options: seed=, frames=, realism.<key>=)") from err
    torch.manual_seed(cfg.seed)
    # the model and the memory policy first: a bad option fails before the clip is rendered
    loaded = load_network(cfg, prog)  # the checkpoint's one read: the weights and their `metric` record
    rec = build_reconstructor(loaded.model, cfg)
    clip = generate(scene, progress=True)
    results = rec.run(list(clip.left))
    # frames/, summary.json and trajectory.png go into the writer's staging folder: the folder is swapped in whole,
    # and a previous demo's files (other frame counts) go with the previous run instead of mixing with this one
    written: dict = {}

    def finish(folder: Path) -> None:
        written["summary"], written["figure"] = _write_summary(cfg, clip, results, rec, folder)

    meta = save_results(results, out, fps=clip.fps, metric=loaded.metric, own=("frames", "summary.json"), finish=finish)
    summary, figure = written["summary"], written["figure"]
    outputs = ", ".join(["frames/", *output_names(meta), "summary.json", *(["trajectory.png"] if figure else [])])
    keys = ("frames", "weights", "depth_median_scaled", "ate_rmse_mm", "ate_static_mm", "fov_iou")
    print(json.dumps({k: summary[k] for k in keys if k in summary}))
    print(f"demo outputs in {out}/: {outputs}")
    print(
        f"next: look at it in 3D with `{next_command('view', str(out))}`, or export it with "
        f"`{next_command('export', str(out))}`"
    )
    return summary


if __name__ == "__main__":
    sys.exit(run_cli(main, "endo3r.demo"))
