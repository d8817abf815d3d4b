"""A tiny Hamlyn dataset whose `baseline_mm` source option decides its depth, and configs with a mix of it alone:
the real adapter and stages, for the tests of how source options enter keys and stale reasons."""

from __future__ import annotations

import shutil
from pathlib import Path

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def write_hamlyn_root(root: Path) -> Path:
    """One rectified Hamlyn sequence (2 frames, 64x48) under `root`, without extrinsics.txt; returns `root`."""
    from endo3r.data.layouts import write_layout
    from endo3r.data.synthetic import SyntheticConfig, generate

    clip = generate(SyntheticConfig(num_frames=2, width=64, height=48, rig="rectified", instrument=False))
    seq = write_layout(clip, "hamlyn", root)
    (seq / "extrinsics.txt").unlink()
    return root


def write_hamlyn_configs(folder: Path) -> Path:
    """A copy of the project's configs in `folder/configs` with the mix `h` (Hamlyn alone); returns that folder."""
    cfg_dir = folder / "configs"
    shutil.copytree(CONFIGS, cfg_dir)
    (cfg_dir / "mixes" / "h.yaml").write_text("datasets:\n  - {name: hamlyn, weight: 1.0}\n")
    return cfg_dir
