"""Rebuild the demo's shipped weights `endo3r/assets/demo_tiny.pth` from nothing (about 10 minutes on one CPU core).

    python -m endo3r.demo_train [key=value ...]      # extra keys go to the training config (e.g. trainer.max_steps=50)

Three steps, each the project's real entry point: `pipeline prepare` of the synthetic mix with the
`data.prepare_overrides` of configs/train/demo.yaml (cached: a rerun skips it), `endo3r.training.train mix=synthetic
exp=demo` into runs/synthetic/demo (resumes if that folder holds a last.ckpt; delete it for a fresh run), and
`export_weights`, which writes the network's weights of the final last.ckpt in Spann3R's public layout
(`{'model': state_dict}`, fp32, readable with `torch.load(weights_only=True)`) plus the `model_config` the run trained
(as `endo3r checkpoint` does), so `reconstruct ckpt=endo3r/assets/demo_tiny.pth` builds the tiny network without
guessing among the configs its shapes fit (tiny, tiny160). `--out PATH` writes elsewhere.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

from endo3r import paths
from endo3r.demo import demo_weights_path
from endo3r.export.checkpoint import export_weights

log = logging.getLogger(__name__)


def main(argv: list[str] | None = None) -> int:
    """Prepare, train, export; returns the exit status."""
    from endo3r.paths import configs_dir
    from endo3r.training.train import compose, run
    from pipeline import RunOptions, prepare
    from pipeline import compose as compose_prepare

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(
        prog="python -m endo3r.demo_train",
        description=__doc__.splitlines()[0],
        epilog="Other key=value arguments go to the training config of exp=demo (e.g. trainer.max_steps=50); "
        "`endo3r train --help` lists the keys.",
    )
    parser.add_argument("--out", default=str(demo_weights_path()), help="where to write the weights")
    args, overrides = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(1)  # the machines are shared: one thread per process beats oversubscription
    try:
        cfg = compose(["mix=synthetic", "exp=demo", *overrides])
        configs = Path(cfg.configs_dir) if cfg.configs_dir else configs_dir()
        prep = compose_prepare(configs, [f"mix={cfg.mix}", f"cache_root={cfg.cache_root}", *cfg.data.prepare_overrides])
        result = prepare(prep, RunOptions())
        if not result.ok:
            print("error: data preparation failed; rerun this command to resume it", file=sys.stderr)
            return 1
        trainer = run(cfg)
        last = Path(cfg.run_dir) / paths.RUN_CHECKPOINTS / "last.ckpt"
        if not last.is_file():
            print(f"error: training wrote no {last}", file=sys.stderr)
            return 1
        path = export_weights(last, args.out)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"demo weights after {trainer.global_step} steps: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
