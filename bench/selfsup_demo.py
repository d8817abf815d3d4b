"""Does GT-free fine-tuning (L_Dflow + L_dep, L_conf off) keep or improve the demo's tiny network? (CPU, ~1 core)

    .venv/bin/python bench/selfsup_demo.py [--steps 100] [--variants both,flow,depth,both_lr1e-5]
                                           [--partial-steps 150] [--partial-variants both,flow]

1. Renders synthetic clips of seeds 200.. (unseen by the shipped weights, which saw 0..11) into
   data/raw/synthetic_selfsup and prepares them with configs/train/selfsup_demo.yaml's `prepare_overrides`
   (DIS flow and SGBM stereo pseudo-depth: labels computed from the images, no GT).
2. For each variant (loss weights flow/depth/conf) fine-tunes through the real entry point
   (`endo3r.training.train.run`, exp=selfsup_demo, its own run_dir) from the shipped weights and exports them.
3. Scores weights before/after with the demo's own summary (`endo3r.demo.main`: median-scaled depth AbsRel, delta1,
   Sim(3) ATE) on held-out clips (seeds 100, 101), averaged over the clips.
4. Harder variant (`--partial-steps N > 0`): the demo recipe (L_conf, GT) stopped at N steps, then the same
   GT-free fine-tuning from that partially trained state.

Prints one JSON line and writes bench/results/selfsup_demo.json. Reruns reuse the rendered clips, the prepare cache
and finished runs (a run whose exported weights_<steps>.pth exists is scored, not retrained). Fine-tuning trains
on the clips of seeds 200..206 (207 is the validation unit, used by the diagnostics; `--train-seeds A B` renders
others, into a raw folder that must hold no other clips, and names its runs `..._seedsA-B`); the diagnostics
evaluate the GT-free terms at the GT pointmaps and at each network's prediction on that held-out unit.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import torch
from _results import environment, repo_relative  # noqa: E402  (bench/ is on sys.path when a script runs)

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

log = logging.getLogger("bench.selfsup_demo")

VARIANTS = {
    "both": ["loss.weights.flow=1.0", "loss.weights.depth=1.0", "loss.weights.conf=0.0"],
    "flow": ["loss.weights.flow=1.0", "loss.weights.depth=0.0", "loss.weights.conf=0.0"],
    "depth": ["loss.weights.flow=0.0", "loss.weights.depth=1.0", "loss.weights.conf=0.0"],
    "both_lr1e-5": ["loss.weights.flow=1.0", "loss.weights.depth=1.0", "loss.weights.conf=0.0", "optim.lr=1e-5"]
    + ["optim.min_lr=1e-6"],
}
"""Training overrides of each GT-free variant (L_conf always 0)."""
TRAIN_SEEDS = (200, 208)
"""Default range [a, b) of the fine-tuning clips' seeds."""


def render(root: Path, seeds: list[int], frames: int) -> None:
    """Render the clips of `seeds` as the synthetic dataset's raw files (skipping those already there)."""
    from endo3r.data.synthetic import SyntheticConfig, generate, save_npz

    for seed in seeds:
        path = root / f"sequence_{seed:04d}.npz"
        if not path.exists():
            log.info("rendering seed %d into %s", seed, path)
            save_npz(generate(SyntheticConfig(num_frames=frames, seed=seed)), path)


def check_raw_seeds(root: Path, seeds: list[int]) -> None:
    """Refuse a raw folder holding clips of other seeds: the prepare reads every clip there, so fine-tuning would
    train on them too and the record's `train_seeds` would be wrong (a folder rendered for another --train-seeds).

    Raises:
        SystemExit: naming the folder, the clips and what to do.
    """
    extra = []
    for path in sorted(root.glob("sequence_*.npz")):
        tail = path.stem.removeprefix("sequence_")
        if not (tail.isdigit() and int(tail) in seeds):
            extra.append(path.name)
    if extra:
        raise SystemExit(
            f"{root} holds {len(extra)} clip(s) outside --train-seeds {seeds[0]}..{seeds[-1]} "
            f"({', '.join(extra[:5])}{', ...' if len(extra) > 5 else ''}); the prepare would train on them too: move "
            "them out of the folder, or pass the --train-seeds range they were rendered for"
        )


def run_tag(train_seeds: tuple[int, int], default: tuple[int, int]) -> str:
    """Suffix of the fine-tuning run names: none for the default seeds (the runs reruns reuse), else the range, so
    runs trained on other clips are never reused as if they were these."""
    return "" if tuple(train_seeds) == tuple(default) else f"_seeds{train_seeds[0]}-{train_seeds[1]}"


def prepare_shards(cfg) -> None:
    """Run `pipeline prepare` for the training config's mix with its prepare overrides (cached)."""
    from pipeline import RunOptions, prepare
    from pipeline import compose as compose_prepare

    prep = compose_prepare(
        REPO / "configs", [f"mix={cfg.mix}", f"cache_root={cfg.cache_root}", *cfg.data.prepare_overrides]
    )
    if not prepare(prep, RunOptions()).ok:
        raise RuntimeError("data preparation failed; rerun to resume it")


def _last_metrics(run_dir: Path) -> dict[str, float]:
    """Means of the logged train/* terms over the last 5 logged steps, and the first logged values."""
    import csv

    files = sorted((run_dir / "logs").glob("version_*/metrics.csv"))
    rows = [r for f in files for r in csv.DictReader(f.open())]
    out: dict[str, float] = {}
    keys = sorted({k for r in rows for k in r if k.startswith("train/")})
    for k in keys:
        vals = [float(r[k]) for r in rows if r.get(k)]
        if vals:
            out[f"{k}/first"] = vals[0]
            out[f"{k}/last5"] = sum(vals[-5:]) / len(vals[-5:])
    return out


def train(exp: str, run_name: str, steps: int, extra: list[str]) -> dict:
    """Train (or reuse) `runs/synthetic/<run_name>` for `steps` steps; returns its weights path, wall time, logs."""
    from endo3r.demo_train import export_weights
    from endo3r.training.train import compose, run

    run_dir = REPO / "runs" / "synthetic" / run_name
    weights = run_dir / f"weights_{steps}.pth"
    cfg = compose(["mix=synthetic", f"exp={exp}", f"run_dir={run_dir}", f"trainer.max_steps={steps}", *extra])
    wall_file = run_dir / f"wall_{steps}.json"
    if not weights.is_file():
        t0 = time.perf_counter()
        trainer = run(cfg)
        if trainer.global_step < steps:
            raise RuntimeError(f"{run_name}: training stopped at step {trainer.global_step} of {steps}")
        export_weights(run_dir / "checkpoints" / "last.ckpt", weights)
        wall_file.write_text(json.dumps(time.perf_counter() - t0))
    wall = json.loads(wall_file.read_text()) if wall_file.is_file() else None
    return {
        "weights": repo_relative(weights),
        "wall_s": wall,
        "overrides": extra,
        "logs": _last_metrics(run_dir),
    }


def score(weights: str | Path, seeds: list[int], frames: int) -> dict:
    """The demo's summary of `weights` on each held-out seed, and the means over the seeds."""
    from endo3r import demo

    per = {}
    with tempfile.TemporaryDirectory() as tmp:
        for s in seeds:
            summ = demo.main([f"ckpt={weights}", f"seed={s}", f"frames={frames}", f"out={tmp}/{s}"])
            d = summ["depth_median_scaled"]
            per[s] = {
                "abs_rel": d["abs_rel"],
                "delta1": d["delta1"],
                "ate_rmse_mm": summ["ate_rmse_mm"],
                "ate_static_mm": summ["ate_static_mm"],
            }
    mean = {k: sum(p[k] for p in per.values()) / len(per) for k in next(iter(per.values()))}
    return {"mean": mean, "per_seed": per}


def _affine_inverse_abs_rel(label: torch.Tensor, label_valid: torch.Tensor, depth: torch.Tensor) -> float:
    """AbsRel of an affine-invariant inverse-depth label (H, W) against GT depth (H, W), after its best
    least-squares scale and shift onto 1/depth: how good a depth the label could teach at best."""
    m = label_valid.bool() & (depth > 0)
    x, y = label[m].double(), 1.0 / depth[m].double()
    A = torch.stack([x, torch.ones_like(x)], 1)
    sc = torch.linalg.lstsq(A, y[:, None]).solution[:, 0]
    d = 1.0 / (A @ sc).clamp_min(1e-9)
    return float(((d - depth[m]).abs() / depth[m]).mean())


@torch.no_grad()
def label_diagnostics(cfg, weights: dict[str, str], batches: int = 2) -> dict:
    """On the first validation batches of the GT-free shards: the GT-free terms at the GT pointmaps and at each
    network's prediction (is GT their minimum?), valid-pixel counts, and the pseudo-depth label's own best AbsRel."""
    from endo3r.geometry.camera import PIXEL_CENTRE
    from endo3r.losses.terms import depth_loss, flow_loss, gt_pointmaps
    from endo3r.model.checkpoint import load_checkpoint
    from endo3r.model.config import load_model_config
    from endo3r.model.endo3r import Endo3R
    from endo3r.training.data import Endo3RDataModule

    dm = Endo3RDataModule(cfg.mix, cfg.cache_root, cfg.data, REPO / "configs")
    dm.setup("fit")
    loader = dm.val_dataloader()[0]
    nets = {}
    for name, path in weights.items():
        net = Endo3R(load_model_config("tiny"))
        load_checkpoint(net, REPO / path)
        nets[name] = net.eval()
    rows: dict[str, list[dict]] = {"gt": [], **{n: [] for n in nets}}
    label_abs_rel, flow_px = [], []
    for i, batch in enumerate(loader):
        if i == batches:
            break
        sup = torch.ones(batch["rgb"].shape[0], dtype=torch.bool)
        gt, _ = gt_pointmaps(batch["depth"], batch["depth_valid"], batch["K"], batch["T_wc"])
        preds = {"gt": gt, **{n: net(batch["rgb"])["pts3d_world"] for n, net in nets.items()}}
        # a sample without a valid K estimates one: about the network's own convention, the GT about the shards'
        # (this project's pixel coordinates, as a network it trains)
        conventions = {"gt": PIXEL_CENTRE, **{n: net.cfg.principal_point for n, net in nets.items()}}
        for name, pts in preds.items():
            pp = conventions[name]
            _, fd = flow_loss(pts, batch["flow_fwd"], batch["flow_valid"], sup, K=batch["K"], principal_point=pp)
            _, dd = depth_loss(
                pts, batch["depth_pseudo"], batch["depth_pseudo_valid"], sup, K=batch["K"], principal_point=pp
            )
            rows[name].append({k: float(v) for k, v in {**fd, **dd}.items()})  # details are 0-dim tensors
        for b in range(batch["rgb"].shape[0]):
            for t in range(batch["rgb"].shape[1]):
                label_abs_rel.append(
                    _affine_inverse_abs_rel(
                        batch["depth_pseudo"][b, t], batch["depth_pseudo_valid"][b, t], batch["depth"][b, t]
                    )
                )
        flow_px.append(float(batch["flow_fwd"].norm(dim=2)[batch["flow_valid"].bool()].mean()))
    mean = {n: {k: sum(r[k] for r in rs) / len(rs) for k in rs[0]} for n, rs in rows.items()}
    return {
        "terms_at": mean,
        "pseudo_depth_best_affine_abs_rel": sum(label_abs_rel) / len(label_abs_rel),
        "flow_label_mean_px": sum(flow_px) / len(flow_px),
    }


def main(argv: list[str] | None = None) -> dict:
    """Run the experiment; returns (and writes) the results."""
    from endo3r.demo import demo_weights_path
    from endo3r.training.train import compose

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100, help="fine-tuning steps per variant")
    parser.add_argument(
        "--variants", default="both,flow,depth,both_lr1e-5", help=f"comma-separated subset of {list(VARIANTS)}"
    )
    parser.add_argument(
        "--train-seeds",
        type=int,
        nargs=2,
        default=TRAIN_SEEDS,
        help="range [a, b) of rendered seeds (the raw folder must hold no others)",
    )
    parser.add_argument("--eval-seeds", type=int, nargs="+", default=[100, 101], help="held-out clips scored")
    parser.add_argument("--eval-frames", type=int, default=24)
    parser.add_argument("--partial-steps", type=int, default=150, help="> 0: also fine-tune a demo run stopped here")
    parser.add_argument("--partial-variants", default="both,flow", help="variants fine-tuned from the partial state")
    parser.add_argument("--out", default=str(REPO / "bench" / "results" / "selfsup_demo.json"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)

    cfg = compose(["mix=synthetic", "exp=selfsup_demo"])
    raw = Path(cfg.data.prepare_overrides[0].split("=", 1)[1].replace("${oc.env:ENDO3R_RAW,data/raw}", "data/raw"))
    check_raw_seeds(REPO / raw, list(range(*args.train_seeds)))
    render(REPO / raw, list(range(*args.train_seeds)), 48)
    tag = run_tag(args.train_seeds, TRAIN_SEEDS)
    prepare_shards(cfg)

    shipped = demo_weights_path()
    results: dict = {
        "bench": "selfsup_demo",
        "device": "cpu, torch threads 1",
        "train_seeds": list(range(*args.train_seeds)),
        "eval": {"seeds": args.eval_seeds, "frames": args.eval_frames, "metrics": "endo3r.demo summary"},
        "config": "configs/train/selfsup_demo.yaml",
        "runs": {},
    }
    results["runs"]["shipped"] = {
        "weights": repo_relative(shipped),
        **score(shipped, args.eval_seeds, args.eval_frames),
    }
    for name in args.variants.split(","):
        extra = VARIANTS[name]
        r = train("selfsup_demo", f"selfsup_demo_{name}_{args.steps}{tag}", args.steps, extra)
        results["runs"][f"shipped+{name}"] = {
            "init": "shipped",
            "steps": args.steps,
            **r,
            **score(r["weights"], args.eval_seeds, args.eval_frames),
        }
        _write(args.out, results)

    if args.partial_steps > 0:
        # The demo recipe itself (L_conf on GT, seeds 0..11), cut short: its cosine schedule ends at partial_steps.
        # Its shards are prepared here (rendered on the first run, cached after): a fresh clone has none.
        prepare_shards(compose(["mix=synthetic", "exp=demo"]))
        base = train("demo", f"selfsup_partial_base_{args.partial_steps}", args.partial_steps, [])
        results["runs"]["partial"] = {
            "steps": args.partial_steps,
            **base,
            **score(base["weights"], args.eval_seeds, args.eval_frames),
        }
        for name in args.partial_variants.split(","):
            extra = [
                f"init_ckpt={REPO / base['weights']}",
                *VARIANTS[name],
            ]
            run_name = f"selfsup_partial{args.partial_steps}_{name}_{args.steps}{tag}"
            r = train("selfsup_demo", run_name, args.steps, extra)
            results["runs"][f"partial+{name}"] = {
                "init": "partial",
                "steps": args.steps,
                **r,
                **score(r["weights"], args.eval_seeds, args.eval_frames),
            }
            _write(args.out, results)
    weights = {k: v["weights"] for k, v in results["runs"].items() if k in ("shipped", "shipped+both", "partial")}
    results["diagnostics"] = label_diagnostics(cfg, weights)
    _write(args.out, results)
    print(json.dumps(results))  # the record, the last line printed, as every bench script does
    print(f"wrote {args.out}", file=sys.stderr)
    return results


def _write(out: str, results: dict) -> None:
    # Rewritten after every run (a long experiment keeps what it measured if stopped), so not `write_result`.
    results.setdefault("environment", environment())
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(out).with_name(Path(out).name + ".tmp")
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(out)


if __name__ == "__main__":
    main()
