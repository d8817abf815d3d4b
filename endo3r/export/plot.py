"""Figures of a reconstruction (matplotlib, the `viz` extra): the camera trajectory, optionally against the truth.

    python -m endo3r.export.plot outputs/clip               # trajectory.txt -> outputs/clip/trajectory.png
    python -m endo3r.export.plot outputs/clip --gt gt.txt   # with a TUM ground truth, Sim(3)-aligned onto it

The reconstruction's world is frame 0's camera (OpenCV axes: x right, y down, z forward), so the three panels
are the views an endoscopist knows: from the front (x-y), from above (x-z) and from the side (z-y). A ground
truth is drawn in its own frame with the estimate Sim(3)-aligned onto it (Umeyama on the camera centres, as the
ATE is computed), so what the figure shows is what `make eval` scores. The axes are labelled in the folder's
units (meta.json `units`: mm for a metric model, else model units), or in mm against a ground truth (the datasets'
TUM files are in mm, and the estimate is aligned onto it).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

from endo3r.data._common import require_file
from endo3r.data.schema import DataError
from endo3r.data.stereomis import read_tum

PANELS = (("x", "y", 0, 1), ("x", "z", 0, 2), ("z", "y", 2, 1))
MODEL_UNITS = "model units"
"""Axis unit of a folder not known to be metric (the writer's meta.json wording is a sentence, too long for an axis)."""


def axis_units(folder_units: object) -> str:
    """The axis unit for a folder's meta.json `units` (None: a folder without one): mm only for a metric folder."""
    from endo3r.export.writer import UNITS_MM

    return UNITS_MM if folder_units == UNITS_MM else MODEL_UNITS


def plot_trajectory(
    T_wc: np.ndarray, out: str | Path, T_wc_gt: np.ndarray | None = None, title: str = "", units: str | None = None
) -> Path:
    """Draw the camera centres of `T_wc` (N, 4, 4) into `out` (PNG), with `T_wc_gt` (N, 4, 4) when given.

    `units` labels the axes (`axis_units` of the folder's meta.json); None: mm against a ground truth (its lengths,
    which the estimate is aligned to), else `MODEL_UNITS`. `out` is
    written through a temporary name, so a failed save leaves a previous figure whole; its suffix picks the format.

    Raises:
        ImportError: matplotlib is missing (install the `viz` extra).
        ValueError: the two trajectories differ in length.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only: works without a display
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise ImportError("plot_trajectory needs matplotlib: pip install 'endo3r[viz]'") from err
    est = np.asarray(T_wc, dtype=np.float64)
    if units is None:
        units = "mm" if T_wc_gt is not None else MODEL_UNITS
    label = "estimate"
    if T_wc_gt is not None:
        from endo3r.evaluation.pose import align_trajectory

        gt = np.asarray(T_wc_gt, dtype=np.float64)
        if gt.shape != est.shape:
            raise ValueError(f"plot_trajectory: {len(est)} estimated poses but {len(gt)} ground-truth poses")
        est = align_trajectory(est, gt, with_scale=True)
        label = "estimate (Sim(3)-aligned)"
    fig, axes = plt.subplots(1, 3, figsize=(12, 4), constrained_layout=True)
    for ax, (a, b, i, j) in zip(axes, PANELS):
        if T_wc_gt is not None:
            ax.plot(gt[:, i, 3], gt[:, j, 3], "-", color="0.5", lw=2, label="ground truth")
        ax.plot(est[:, i, 3], est[:, j, 3], "-", color="tab:red", lw=1.2, label=label)
        ax.plot(est[:1, i, 3], est[:1, j, 3], "o", color="tab:red", ms=4)
        ax.set_xlabel(f"{a} ({units})")
        ax.set_ylabel(f"{b} ({units})")
        ax.set_aspect("equal", adjustable="datalim")
        if b == "y":
            ax.invert_yaxis()  # image y points down
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    from endo3r.export.writer import _replace_bytes

    out = Path(out)
    buf = io.BytesIO()  # rendered whole before the file is touched
    try:
        fig.savefig(buf, format=out.suffix.lstrip(".") or "png", dpi=120)
    finally:
        plt.close(fig)
    _replace_bytes(out, buf.getvalue(), fsync=True)
    return out


def _folder_units(folder: Path) -> object:
    """meta.json `units` of a reconstruction folder; None when it has no meta.json (or no `units`)."""
    from endo3r.export.scene import read_meta

    path = folder / "meta.json"
    return read_meta(path).get("units") if path.is_file() else None


def main(argv: list[str] | None = None) -> int:
    """CLI entry; returns the exit status."""
    p = argparse.ArgumentParser(prog="python -m endo3r.export.plot", description=__doc__.splitlines()[0])
    p.add_argument("folder", help="a reconstruct / demo output folder (holding trajectory.txt)")
    p.add_argument("--gt", help="ground-truth trajectory, TUM format in mm, the same frames")
    p.add_argument("--out", help="PNG path (default <folder>/trajectory.png)")
    a = p.parse_args(argv)
    folder = Path(a.folder)
    try:
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no such folder (expected a reconstruct / demo output folder)")
        # checked here: read_tum's own message calls whatever it reads a ground truth
        estimate = require_file(folder / "trajectory.txt", "estimated trajectory (written by reconstruct / demo)")
        est = read_tum(estimate, scale_mm=1.0)[1]  # our files are already in model units
        gt = read_tum(Path(a.gt), scale_mm=1.0)[1] if a.gt else None
        units = None if gt is not None else axis_units(_folder_units(folder))
        path = plot_trajectory(est, a.out or folder / "trajectory.png", gt, title=folder.name, units=units)
    except (ImportError, ValueError, FileNotFoundError, DataError) as e:  # read_tum: DataError, a RuntimeError
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"trajectory figure in {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
