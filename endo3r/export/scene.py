"""Export a finished `python -m endo3r.reconstruct` folder to COLMAP and / or nerfstudio.

CLI: ``python -m endo3r.export.scene <out_dir> --to colmap,nerfstudio [--text]``

Reads trajectory.txt (TUM, camera-to-world), K.txt, meta.json, points.ply, images/ and depth/*.png, and writes, in
the same folder, the layout the downstream tools expect:

- colmap: `<out>/colmap/sparse/0/{cameras,images,points3D,rigs,frames}.bin` with image names relative to
  `<out>/images`, plus a relative link `<out>/colmap/images -> ../images`, so `<out>` is a nerfstudio `colmap`
  dataset (its defaults: colmap/sparse/0 and images/) and `<out>/colmap` a plain COLMAP project (images/ +
  sparse/0, what 3D Gaussian splatting trainers take as their source path).
- nerfstudio: `<out>/transforms.json` referencing images/, depth/*.png and points.ply.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endo3r.data.schema import DataError

logger = logging.getLogger(__name__)

FORMATS = ("colmap", "nerfstudio")
"""Export formats `export_scene` knows."""

RERUN_HINT = "rerun `python -m endo3r.reconstruct ... images=true` (folders written before images/ existed lack it)"


@dataclass
class ReconstructionFolder:
    """What the exporters need from a reconstruction folder, checked for consistency."""

    root: Path
    """The folder written by `ResultWriter`."""
    K: np.ndarray
    """(3, 3) float64 intrinsics at `size_hw`, pixel centres at integers."""
    size_hw: tuple[int, int]
    """(H, W) of the frames."""
    indices: np.ndarray
    """(N,) int frame indices, in trajectory order."""
    T_wc: np.ndarray
    """(N, 4, 4) float64 camera-to-world (OpenCV axes, model units)."""
    image_names: list[str]
    """N file names inside images/ (e.g. 000000.png)."""
    depth_png_scale: float | None
    """PNG value per model unit of depth/*.png (depth = png / scale); None when meta.json has none."""
    has_depth_png: bool
    """Whether depth/{index:06d}.png exists for every frame."""
    ply: Path
    """The fused point cloud (binary PLY)."""


def check_formats(formats: Iterable[str], what: str = "export") -> list[str]:
    """The formats (an iterable, or one comma-separated string) as a list, each checked against `FORMATS`.

    Raises:
        ValueError: an unknown format or none at all, naming `what`.
    """
    if isinstance(formats, str):  # "colmap" or "colmap,nerfstudio": a bare string would iterate per character
        formats = formats.split(",")
    formats = [str(f).strip() for f in formats if str(f).strip()]
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ValueError(f"{what}: expected one or more of {', '.join(FORMATS)}, got {formats or 'none'}")
    return formats


def _require(path: Path, what: str) -> Path:
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing {what}; is {path.parent} a finished reconstruction folder?")
    return path


def load_reconstruction_folder(root: str | Path) -> ReconstructionFolder:
    """Read and check a reconstruction folder.

    Raises:
        FileNotFoundError: a file the exporters need is missing (named; for images/ with the hint to rerun).
        ValueError / DataError: a file is malformed or the files disagree (frame count, image size).
    """
    from endo3r.data.stereomis import read_tum

    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a folder (expected the out= folder of endo3r.reconstruct)")
    meta_path = _require(root / "meta.json", "meta.json (written when the reconstruction finished)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{meta_path}: not valid JSON ({err})") from err
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_path}: expected a JSON object (fps, image_size_hw, ...), got {type(meta).__name__}")
    try:
        K = np.loadtxt(_require(root / "K.txt", "K.txt (3x3 intrinsics)"), dtype=np.float64, ndmin=2)
    except ValueError as err:  # numpy's message names neither the file nor what it should hold
        raise ValueError(f"{root / 'K.txt'}: expected a 3x3 matrix of numbers ({err})") from err
    if K.shape != (3, 3):
        raise ValueError(f"{root / 'K.txt'}: expected a 3x3 matrix, got shape {K.shape}")
    ply = _require(root / "points.ply", "points.ply (fused point cloud)")
    times, T_wc = read_tum(_require(root / "trajectory.txt", "trajectory.txt (TUM camera-to-world)"), 1.0)
    images_dir = root / "images"
    if not images_dir.is_dir() or not meta.get("images"):
        raise FileNotFoundError(f"{images_dir}: missing the input frames (images/{{index:06d}}.png); {RERUN_HINT}")
    if "fps" not in meta or "image_size_hw" not in meta:
        raise ValueError(f"{meta_path}: expected keys fps and image_size_hw; {RERUN_HINT}")
    try:
        fps = float(meta["fps"])
    except (TypeError, ValueError):
        fps = float("nan")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"{meta_path}: expected a positive frame rate under fps, got {meta['fps']!r}")
    # trajectory.txt holds timestamps index / fps, the only record of which frame each line is
    indices = np.rint(times * fps).astype(int)
    if len(np.unique(indices)) != len(indices):
        raise ValueError(f"{root / 'trajectory.txt'}: timestamps x fps={meta['fps']} give repeated frame indices")
    if "frames" in meta and int(meta["frames"]) != len(indices):
        raise ValueError(f"{root}: meta.json says {meta['frames']} frames, trajectory.txt has {len(indices)} lines")
    names = [f"{i:06d}.png" for i in indices]
    missing = [n for n in names if not (images_dir / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{images_dir}: missing {len(missing)} of {len(names)} frames (e.g. {missing[0]})")
    size_hw = (int(meta["image_size_hw"][0]), int(meta["image_size_hw"][1]))
    first = cv2.imread(str(images_dir / names[0]), cv2.IMREAD_UNCHANGED)
    if first is None or first.shape[:2] != size_hw:
        got = "unreadable" if first is None else f"{first.shape[1]}x{first.shape[0]}"
        raise ValueError(f"{images_dir / names[0]}: expected a {size_hw[1]}x{size_hw[0]} image (K's size), got {got}")
    scale = meta.get("depth_png_scale")
    has_depth = scale is not None and all((root / "depth" / n).is_file() for n in names)
    return ReconstructionFolder(
        root=root,
        K=K,
        size_hw=size_hw,
        indices=indices,
        T_wc=T_wc,
        image_names=names,
        depth_png_scale=float(scale) if scale is not None else None,
        has_depth_png=has_depth,
        ply=ply,
    )


def export_colmap(folder: ReconstructionFolder, text: bool = False) -> Path:
    """Write `<root>/colmap/sparse/0` (binary; `text` adds the .txt files) and link `<root>/colmap/images`."""
    from endo3r.export.colmap import write_colmap
    from endo3r.export.ply import read_ply

    xyz, rgb = read_ply(folder.ply)
    sparse = write_colmap(
        folder.root / "colmap" / "sparse" / "0", folder.K, folder.size_hw, folder.T_wc, folder.image_names,
        xyz, rgb, binary=True, text=text,
    )  # fmt: skip
    link = folder.root / "colmap" / "images"
    if not link.exists():
        try:
            os.symlink(Path("..") / "images", link, target_is_directory=True)
        except OSError as err:  # e.g. a file system without links: the model itself is complete
            logger.warning(
                "%s: cannot link ../images (%s); point COLMAP tools at %s", link, err, folder.root / "images"
            )
    return sparse


def export_nerfstudio(folder: ReconstructionFolder) -> Path:
    """Write `<root>/transforms.json` (with depth PNGs when present, and the PLY for splatfacto)."""
    from endo3r.export.nerfstudio import transforms_dict, write_transforms

    depth = [f"depth/{n}" for n in folder.image_names] if folder.has_depth_png else None
    if depth is None:
        logger.warning("%s: no depth PNGs for every frame; transforms.json without depth_file_path", folder.root)
    content = transforms_dict(
        folder.K, folder.size_hw, folder.T_wc, [f"images/{n}" for n in folder.image_names],
        depth_paths=depth, depth_png_scale=folder.depth_png_scale, ply_path=folder.ply.name,
    )  # fmt: skip
    return write_transforms(folder.root / "transforms.json", content)


def export_scene(root: str | Path, formats: Iterable[str] = FORMATS, text: bool = False) -> dict[str, Path]:
    """Export a reconstruction folder to each of `formats`; returns {format: path written}."""
    formats = check_formats(formats)
    folder = load_reconstruction_folder(root)
    written: dict[str, Path] = {}
    for fmt in formats:
        written[fmt] = export_colmap(folder, text=text) if fmt == "colmap" else export_nerfstudio(folder)
    return written


def main(argv: list[str] | None = None) -> dict[str, Path]:
    """CLI entry (see the module docstring)."""
    parser = argparse.ArgumentParser(
        prog="python -m endo3r.export.scene", description="Export an endo3r.reconstruct folder to COLMAP / nerfstudio."
    )
    parser.add_argument("out_dir", type=Path, help="folder written by python -m endo3r.reconstruct (out=...)")
    parser.add_argument("--to", default=",".join(FORMATS), help=f"comma-separated formats: {', '.join(FORMATS)}")
    parser.add_argument("--text", action="store_true", help="also write the COLMAP model as .txt files")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        written = export_scene(args.out_dir, args.to.split(","), text=args.text)
    except (FileNotFoundError, ValueError, DataError) as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    for fmt, path in written.items():
        print(f"{fmt}: wrote {path}")
    return written


if __name__ == "__main__":
    main(sys.argv[1:])
