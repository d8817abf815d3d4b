"""Export a finished `python -m endo3r.reconstruct` folder to COLMAP and / or nerfstudio.

CLI: ``python -m endo3r.export.scene <out_dir> --to colmap,nerfstudio [--text] [--keep-failed-poses]``

Reads trajectory.txt (TUM, camera-to-world), K.txt, meta.json, points.ply, images/ and depth/*.png, and writes, in
the same folder, the layout the downstream tools expect:

- colmap: `<out>/colmap/sparse/0/{cameras,images,points3D,rigs,frames}.bin` with image names relative to
  `<out>/images`, plus a relative link `<out>/colmap/images -> ../images`, so `<out>` is a nerfstudio `colmap`
  dataset (its defaults: colmap/sparse/0 and images/) and `<out>/colmap` a plain COLMAP project (images/ +
  sparse/0, what 3D Gaussian splatting trainers take as their source path).
- nerfstudio: `<out>/transforms.json` referencing images/, depth/*.png and points.ply (not an empty one: splatfacto
  then starts from random points).

A path of that layout that holds something of another kind (a file named colmap, a folder or FIFO named
transforms.json, a link at colmap/sparse/0, which is replaced whole) is refused before anything is written, naming
it (exit status 2); a colmap/ that links to a folder elsewhere is written through, its images link made from there.

Field-of-view masks: when the reconstruction tracked a scope's black surround (meta.json `fov_mask`, the file
`fov_mask.png` the writer keeps: the last frame's mask, the widest, since masks only grow), the exports carry it so
splatting / NeRF trainers and COLMAP ignore the surround (PNG, single channel, the image's size, 255 = keep,
0 = ignore):

- nerfstudio: `<out>/masks/<image name>` and a `mask_path` in every frame of transforms.json; the same folder is
  what nerfstudio's `colmap` dataparser takes with `--masks-path masks` (it looks for `masks/<image stem>.png`).
- colmap: `<out>/colmap/masks/<image name>.png` (`000000.png.png`), the layout COLMAP's feature extractor reads
  with `--ImageReader.mask_path <out>/colmap/masks` (no features where the mask is 0).

Without a mask (no surround found, `fov=false`, or a folder written before masks were kept) nothing of this is
written, and mask files a previous export left are removed. The depth PNGs are already 0 outside each frame's own
mask (the writer gets NaN depth there); that mask lies inside the exported (last) one except for the first frames
of a dim start, which the estimator still took as all inside: their PNGs hold depth in the surround, which the
exported mask hides from a trainer (COLMAP reads no depth).

Frames whose camera fit failed (meta.json `pose_failed_frames`: their T_wc is the previous frame's) are left out of
both unless `keep_failed_poses` (`--keep-failed-poses`): a stale camera would teach a NeRF / splatting trainer the
wrong view of that image. Folders written before the key existed have no such record and export every frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endo3r.cli import Stopped, display_path, next_command, run_guarded
from endo3r.data._common import _SIGNATURES, check_K
from endo3r.export.staging import (
    OUTPUT_ERRNOS,
    Kind,
    check_file_target,
    check_folder_target,
    describe,
    output_error,
    path_kind,
    what_is_at,
)
from pipeline.progress import progress_bar
from pipeline.stop import Terminated
from pipeline.store import first_few

logger = logging.getLogger(__name__)

FORMATS = ("colmap", "nerfstudio")
"""Export formats `export_scene` knows."""

FOV_MASK_FILE = "fov_mask.png"
"""The writer's field-of-view mask in a reconstruction folder (uint8, 255 = inside, 0 = the surround)."""
NERFSTUDIO_MASKS = "masks"
"""Folder (under the reconstruction folder) of the per-frame masks transforms.json's `mask_path` names."""
COLMAP_MASKS = Path("colmap") / "masks"
"""Folder (under the reconstruction folder) of COLMAP's per-image masks (`--ImageReader.mask_path`)."""
_MASK_FILE = re.compile(r"^\d{6,}\.png(\.png)?(\.tmp)?$")  # the mask names the exports write, nothing else


def _rerun_hint() -> str:
    """How to get the input frames into a reconstruction folder, with the command as the user can run it here."""
    rerun = next_command("reconstruct", "...", "images=true")
    return f"rerun `{rerun}` (folders written before images/ existed lack it)"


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
    pose_failed: np.ndarray | None = None
    """(N,) bool, True for frames whose camera fit failed (meta.json `pose_failed_frames`); None = all False (a
    folder that records none)."""
    fov_mask: np.ndarray | None = None
    """(H, W) bool field of view, True inside (fov_mask.png); None when the folder has none (no surround)."""

    def __post_init__(self) -> None:
        if self.pose_failed is None:
            self.pose_failed = np.zeros(len(self.indices), bool)

    def frames_to_export(self, keep_failed_poses: bool = False) -> tuple[np.ndarray, list[str]]:
        """T_wc (M, 4, 4) and the M image names of the frames an export writes: those whose camera fit succeeded,
        or every frame with `keep_failed_poses`; logs how many it leaves out.

        Raises:
            ValueError: every frame's camera fit failed (and `keep_failed_poses` is off): nothing to export.
        """
        keep = np.ones(len(self.indices), bool) if keep_failed_poses else ~self.pose_failed
        left_out = int((~keep).sum())
        if left_out:
            logger.info(
                "%s: leaving out %d of %d frames whose camera fit failed (meta.json pose_failed_frames; "
                "--keep-failed-poses keeps them)", self.root, left_out, len(keep),
            )  # fmt: skip
        if not keep.any():
            raise ValueError(
                f"{self.root}: the camera fit failed for all {len(keep)} frames (meta.json pose_failed_frames): "
                "nothing to export; --keep-failed-poses (keep_failed_poses=True) exports their carried-over cameras"
            )
        return self.T_wc[keep], [n for n, k in zip(self.image_names, keep, strict=True) if k]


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
    """`path` if it is a regular file; a folder or a FIFO there would read as a bare OS error, or hang the read."""
    if path.is_file():
        return path
    found = what_is_at(path)
    if found.kind is Kind.NOTHING and not found.is_link:
        raise FileNotFoundError(f"{path}: missing {what}; is {path.parent} a finished reconstruction folder?")
    raise ValueError(f"{path}: is {describe(found)}, expected the file {what}")


def read_meta(meta_path: Path) -> dict:
    """A reconstruction folder's meta.json as a dict.

    Raises:
        ValueError: not JSON, or not a JSON object, naming the file.
    """
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{meta_path}: not valid JSON ({err})") from err
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_path}: expected a JSON object (fps, image_size_hw, ...), got {type(meta).__name__}")
    return meta


def load_reconstruction_folder(root: str | Path, frame_files: bool = True) -> ReconstructionFolder:
    """Read and check a reconstruction folder.

    With `frame_files`, every frame's image and depth PNG is checked from its header (no pixels are read): the
    frames' size, and 16-bit single-channel depth (the viewer, which reads a frame only to show it and names a bad one
    then, turns it off).

    Raises:
        FileNotFoundError: a file the exporters need is missing (named; for images/ with the hint to rerun).
        ValueError / DataError: a file the exporters read is a folder, a FIFO or the like (named, with what it is), a
            file is malformed (intrinsics not finite, with a focal length that is not positive
            or a last row other than [0, 0, 1], a non-finite camera, a meta.json key of the wrong type) or the files
            disagree (frame count, image size), naming the file (and the meta.json key or trajectory.txt line).
    """
    from endo3r.data.stereomis import read_tum

    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a folder (expected the out= folder of endo3r.reconstruct)")
    if not os.path.lexists(root / "meta.json"):
        outer = _enclosing_reconstruction(root)
        if outer is not None:  # `<run>/colmap` or `<run>/images` given for `<run>`
            raise FileNotFoundError(
                f"{root}: a folder inside the reconstruction folder {outer}, not one itself; pass {outer}"
            )
    if next(root.iterdir(), None) is None:  # say so, rather than name the first of its files that is missing
        raise FileNotFoundError(
            f"{root}: an empty folder (expected the out= folder of endo3r.reconstruct: meta.json, K.txt, "
            "trajectory.txt, points.ply, images/, depth/)"
        )
    meta_path = _require(root / "meta.json", "meta.json (written when the reconstruction finished)")
    meta = read_meta(meta_path)
    K_path = _require(root / "K.txt", "K.txt (3x3 intrinsics)")
    try:
        K = np.loadtxt(K_path, dtype=np.float64, ndmin=2)
    except ValueError as err:  # numpy's message names neither the file nor what it should hold
        raise ValueError(f"{root / 'K.txt'}: expected a 3x3 matrix of numbers ({err})") from err
    # the last row is checked too: the exporters write fx, fy, cx, cy alone, so a K.txt with another last row (a
    # scaled homogeneous K) would export as another camera than the one it holds
    K = check_K(K, str(root / "K.txt"))
    ply = _require(root / "points.ply", "points.ply (fused point cloud)")
    trajectory = _require(root / "trajectory.txt", "trajectory.txt (TUM camera-to-world)")
    times, T_wc = read_tum(trajectory, 1.0)
    _check_finite_poses(trajectory, times, T_wc)
    images_dir = root / "images"
    if os.path.lexists(images_dir) and not images_dir.is_dir():
        raise ValueError(f"{images_dir}: is {path_kind(images_dir)}, expected the folder of the input frames")
    if not images_dir.is_dir() or not meta.get("images"):
        raise FileNotFoundError(f"{images_dir}: missing the input frames (images/{{index:06d}}.png); {_rerun_hint()}")
    if "fps" not in meta or "image_size_hw" not in meta:
        raise ValueError(f"{meta_path}: expected keys fps and image_size_hw; {_rerun_hint()}")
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
    if "frames" in meta:
        if not (_is_int(meta["frames"]) and meta["frames"] >= 0):
            raise ValueError(f"{meta_path}: expected frames to be the number of frames, got {meta['frames']!r}")
        if meta["frames"] != len(indices):
            raise ValueError(f"{root}: meta.json says {meta['frames']} frames, trajectory.txt has {len(indices)} lines")
    names = [f"{i:06d}.png" for i in indices]
    missing = [n for n in names if not (images_dir / n).is_file()]
    if missing:
        found = what_is_at(images_dir / missing[0])
        there = "" if found.kind is Kind.NOTHING and not found.is_link else f", which is {describe(found)}"
        raise FileNotFoundError(
            f"{images_dir}: missing {len(missing)} of {len(names)} frames (e.g. {missing[0]}{there})"
        )
    hw = meta["image_size_hw"]
    if not (isinstance(hw, list) and len(hw) == 2 and all(_is_int(v) and v > 0 for v in hw)):
        raise ValueError(f"{meta_path}: expected image_size_hw to be [height, width] in pixels, got {hw!r}")
    size_hw = (hw[0], hw[1])
    for name in names if frame_files else []:  # a trainer would pair a frame of another size with K (of this size)
        _check_png(images_dir / name, size_hw, "image (K's size)")
    pose_failed = _pose_failed(meta, meta_path, indices)
    fov_mask = _fov_mask(root, meta, size_hw)
    scale = meta.get("depth_png_scale")
    if scale is not None and not (
        isinstance(scale, int | float) and not isinstance(scale, bool) and np.isfinite(scale) and scale > 0
    ):
        raise ValueError(
            f"{meta_path}: expected depth_png_scale to be a positive number (PNG value per model unit), got {scale!r}"
        )
    has_depth = scale is not None and all((root / "depth" / n).is_file() for n in names)
    if has_depth and frame_files:
        for name in names:  # an 8-bit or resized depth PNG would be read as depth by the trainer
            _check_png(root / "depth" / name, size_hw, "depth PNG", depth=True)
    return ReconstructionFolder(
        root=root,
        K=K,
        size_hw=size_hw,
        indices=indices,
        T_wc=T_wc,
        image_names=names,
        depth_png_scale=None if scale is None else float(scale),
        has_depth_png=has_depth,
        ply=ply,
        pose_failed=pose_failed,
        fov_mask=fov_mask,
    )


def _enclosing_reconstruction(root: Path) -> str | None:
    """The nearest folder above `root` that holds a finished reconstruction (meta.json and trajectory.txt), as a
    message shows it (relative to the working folder when inside it), or None."""
    for above in Path(os.path.abspath(root)).parents:
        if (above / "meta.json").is_file() and (above / "trajectory.txt").is_file():
            return display_path(above) if above != Path.cwd() else "."
    return None


def _is_int(value: object) -> bool:
    """Whether a JSON value is an integer (JSON true / false load as bool, an int subclass)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _check_finite_poses(path: Path, times: np.ndarray, T_wc: np.ndarray) -> None:
    """Refuse a trajectory with a non-finite timestamp or camera (`read_tum` checks the quaternion only), naming the
    first such line of `path`."""
    bad = np.flatnonzero(~np.isfinite(times) | ~np.isfinite(T_wc).all((1, 2)))
    if not bad.size:
        return
    lines = [line.strip() for line in path.read_text().splitlines()]
    pose_lines = [n for n, line in enumerate(lines, 1) if line and not line.startswith("#")]  # as read_tum skips
    raise ValueError(
        f"{path}: line {pose_lines[bad[0]]}: expected a finite timestamp and camera position, got "
        f"t={times[bad[0]]}, position {T_wc[bad[0], :3, 3].tolist()} ({len(bad)} such line(s))"
    )


_PNG_GREY = 0  # IHDR colour type of a single-channel image


def _check_png(path: Path, size_hw: tuple[int, int], what: str, depth: bool = False) -> None:
    """Refuse a PNG that is not `size_hw` (H, W) or, with `depth`, not 16-bit single-channel; reads only the header.

    Raises:
        ValueError: naming `path`, what it should be and what it is.
    """
    with open(path, "rb") as f:
        head = f.read(26)  # signature, IHDR length and type, width, height, bit depth, colour type
    h, w = size_hw
    expected = f"a 16-bit single-channel {w}x{h} {what}" if depth else f"a {w}x{h} {what}"
    if len(head) < 26 or not head.startswith(_SIGNATURES[".png"]) or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: expected {expected}, got a file that is not a PNG")
    got_w, got_h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    bits, colour = head[24], head[25]
    if (got_h, got_w) != size_hw or (depth and (bits, colour) != (16, _PNG_GREY)):
        kind = f", {bits}-bit {'single-channel' if colour == _PNG_GREY else 'multi-channel'}" if depth else ""
        raise ValueError(f"{path}: expected {expected}, got {got_w}x{got_h}{kind}")


def _pose_failed(meta: dict, meta_path: Path, indices: np.ndarray) -> np.ndarray:
    """(N,) bool over `indices`: the frames meta.json lists under `pose_failed_frames` (none when it has no key)."""
    listed = meta.get("pose_failed_frames", [])
    if not isinstance(listed, list) or not all(_is_int(i) for i in listed):
        raise ValueError(f"{meta_path}: expected pose_failed_frames to be a list of frame indices, got {listed!r}")
    unknown = sorted(set(listed) - set(indices.tolist()))
    if unknown:
        raise ValueError(
            f"{meta_path}: pose_failed_frames lists frame(s) {unknown[:5]} that trajectory.txt does not have"
        )
    return np.isin(indices, listed)


def _fov_mask(root: Path, meta: dict, size_hw: tuple[int, int]) -> np.ndarray | None:
    """(H, W) bool field of view from fov_mask.png when meta.json lists one (`fov_mask`), else None.

    Raises:
        FileNotFoundError: meta.json lists the mask but the file is missing.
        ValueError: the file is not a single-channel 8-bit image of the frames' size, or holds no inside pixel.
    """
    if meta.get("fov_mask") is None:
        return None
    path = _require(root / FOV_MASK_FILE, f"{FOV_MASK_FILE} (meta.json fov_mask lists it)")
    png = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    h, w = size_hw
    if png is None or png.dtype != np.uint8 or png.shape != (h, w):
        got = "unreadable" if png is None else f"{png.dtype} {png.shape}"
        raise ValueError(f"{path}: expected a single-channel uint8 {w}x{h} mask (the frames' size), got {got}")
    mask = png > 0
    if not mask.any():  # an all-0 mask would tell every trainer to ignore every pixel
        raise ValueError(f"{path}: no pixel is inside the field of view (expected 255 inside, 0 outside)")
    return mask


def _clear_masks(folder: Path) -> int:
    """Remove the mask files an earlier export wrote in `folder` (only names it writes); returns how many."""
    removed = 0
    if folder.is_dir():
        for path in folder.iterdir():
            if _MASK_FILE.match(path.name) and path.is_file():
                path.unlink()
                removed += 1
    return removed


def write_masks(folder: Path, mask: np.ndarray | None, file_names: Iterable[str]) -> Path | None:
    """Write `mask` as `folder/<name>` for every name (replacing what an earlier export left there); with no mask,
    only remove an earlier export's mask files.

    Args:
        folder: the masks folder.
        mask: (H, W) bool, True = keep; None = no mask.
        file_names: the mask file names, one per exported image.

    Returns:
        `folder`, or None without a mask.
    """
    removed = _clear_masks(folder)
    if mask is None:
        if removed:
            logger.info("%s: removed %d mask file(s) of an earlier export (no fov mask now)", folder, removed)
        return None
    folder.mkdir(parents=True, exist_ok=True)
    from endo3r.export.writer import _png_bytes, _replace_bytes

    data = _png_bytes(mask.astype(np.uint8) * 255, folder)  # one mask for every frame: encoded once
    for name in progress_bar(list(file_names), desc="fov masks", unit="file", leave=False):
        _replace_bytes(folder / name, data)
    return folder


def colmap_mask_hint(root: str | Path) -> str:
    """The COLMAP feature-extractor option that reads the exported masks of reconstruction folder `root`."""
    return f"--ImageReader.mask_path {Path(root) / COLMAP_MASKS}"


def export_colmap(folder: ReconstructionFolder, text: bool = False, keep_failed_poses: bool = False) -> Path:
    """Write `<root>/colmap/sparse/0` (binary; `text` adds the .txt files), link `<root>/colmap/images` and, with a
    field-of-view mask, write `<root>/colmap/masks/<image name>.png` (`--ImageReader.mask_path`).

    Frames whose camera fit failed are left out unless `keep_failed_poses` (see the module docstring).
    """
    from endo3r.export.colmap import write_colmap
    from endo3r.export.ply import read_ply

    T_wc, names = folder.frames_to_export(keep_failed_poses)
    xyz, rgb = read_ply(folder.ply)
    finite = np.isfinite(xyz).all(1)  # folders written before the writer dropped non-finite points may hold some
    if not finite.all():
        logger.warning("%s: leaving out %d non-finite point(s)", folder.ply, int((~finite).sum()))
        xyz, rgb = xyz[finite], None if rgb is None else rgb[finite]
    sparse = write_colmap(
        folder.root / "colmap" / "sparse" / "0", folder.K, folder.size_hw, T_wc, names,
        xyz, rgb, binary=True, text=text,
    )  # fmt: skip
    from endo3r.export.colmap import colmap_mask_name

    masks = write_masks(folder.root / COLMAP_MASKS, folder.fov_mask, [colmap_mask_name(n) for n in names])
    if masks is not None:
        logger.info("%s: field-of-view masks for COLMAP (%s)", masks, colmap_mask_hint(folder.root))
    link_images(folder.root)
    return sparse


def link_images(root: Path) -> None:
    """Make `<root>/colmap/images` a relative link to `<root>/images`, unless something the user made is there: a
    real folder (their own copy of the frames) or a link to another existing folder (frames kept elsewhere, e.g.
    at full resolution) is kept as it is.

    A link to nothing (a stale one, or one that leads back to itself) is replaced, and so is one to the run's own
    images under another spelling (an absolute path, which breaks when the folder moves). The link is relative
    from where colmap/ really is: through a `colmap` that links to a folder outside `root`, `../images` would name
    the images beside that folder.
    """
    link = root / "colmap" / "images"
    images = root / "images"
    target = os.path.relpath(os.path.realpath(root) + os.sep + "images", os.path.realpath(link.parent))
    found = what_is_at(link)
    if found.kind is Kind.FOLDER:
        if not found.is_link or found.link == target:
            return
        if not os.path.samefile(link, images):
            logger.info("%s: keeping the link to %s (COLMAP reads the frames there, not %s)", link, found.link, images)
            return
        link.unlink()  # the run's own frames, spelt so that a moved folder would lose them
    elif found.is_link:  # checked up front: only a link to nothing gets here
        logger.info("%s: replacing the link to %s (%s)", link, found.link, describe(found))
        link.unlink()
    try:
        os.symlink(target, link, target_is_directory=True)
    except OSError as err:  # e.g. a file system without links: the model itself is complete
        logger.warning("%s: cannot link %s (%s); point COLMAP tools at %s", link, target, err, images)


def export_nerfstudio(folder: ReconstructionFolder, keep_failed_poses: bool = False) -> Path:
    """Write `<root>/transforms.json` (with depth PNGs when present, the PLY for splatfacto unless it holds no point,
    and with a field-of-view mask `<root>/masks/<image name>` and each frame's `mask_path`).

    Frames whose camera fit failed are left out unless `keep_failed_poses` (see the module docstring).
    """
    from endo3r.export.nerfstudio import transforms_dict, write_transforms
    from endo3r.export.ply import ply_vertex_count

    T_wc, names = folder.frames_to_export(keep_failed_poses)
    ply_path: str | None = folder.ply.name
    if ply_vertex_count(folder.ply) == 0:  # splatfacto cannot initialise from no points; without the key it starts
        ply_path = None  # from random ones
        logger.warning(
            "%s: no points; transforms.json without ply_file_path (splatfacto starts from random points)", folder.ply
        )
    depth = [f"depth/{n}" for n in names] if folder.has_depth_png else None
    if depth is None:  # nerfstudio takes a depth for every frame or for none
        missing = [f"depth/{n}" for n in folder.image_names if not (folder.root / "depth" / n).is_file()]
        if folder.depth_png_scale is None:
            why = "meta.json has no depth_png_scale"
        else:
            why = f"{first_few(missing)} missing ({len(missing)} of {len(folder.image_names)} frames)"
        logger.warning("%s: %s; transforms.json without depth_file_path for any frame", folder.root, why)
    masks = write_masks(folder.root / NERFSTUDIO_MASKS, folder.fov_mask, names)  # masks/<image name>
    content = transforms_dict(
        folder.K, folder.size_hw, T_wc, [f"images/{n}" for n in names],
        depth_paths=depth, depth_png_scale=folder.depth_png_scale, ply_path=ply_path,
        mask_paths=None if masks is None else [f"{NERFSTUDIO_MASKS}/{n}" for n in names],
    )  # fmt: skip
    return write_transforms(folder.root / "transforms.json", content)


def check_export_targets(folder: ReconstructionFolder, formats: Iterable[str]) -> None:
    """Refuse, before anything is written, a path the exports of `formats` write that holds something of another
    kind (a file named colmap, a folder named transforms.json, a FIFO): half an export would be written before the OS
    stopped it with a bare "[Errno 20] Not a directory", naming neither the path nor what belongs there.

    A link to a folder is written through, except at colmap/sparse/0, which is replaced whole by a rename.

    Raises:
        ValueError: naming the path, what is there and what the export writes there.
    """
    root = folder.root
    masks = folder.fov_mask is not None
    if "colmap" in formats:
        model = "the COLMAP model (colmap/sparse/0)"
        check_folder_target(root / "colmap", model)
        check_folder_target(root / "colmap" / "sparse", model)
        check_folder_target(root / "colmap" / "sparse" / "0", model, link_ok=False)
        images = root / "colmap" / "images"
        found = what_is_at(images)
        # a folder (or a link to one) is kept; a link to nothing, or a loop, is remade
        if not (found.kind in (Kind.NOTHING, Kind.FOLDER) or (found.is_link and found.kind is Kind.LOOP)):
            raise ValueError(
                f"{images}: is {describe(found)}; the colmap export links it to ../images (the frames of the "
                "COLMAP project), or keeps a folder or a link to one there: move it away or remove it"
            )
        if masks:
            check_folder_target(root / COLMAP_MASKS, "COLMAP's field-of-view masks")
    if "nerfstudio" in formats:
        check_file_target(root / "transforms.json", "the nerfstudio transforms.json")
        if masks:
            check_folder_target(root / NERFSTUDIO_MASKS, "nerfstudio's field-of-view masks")


def export_scene(
    root: str | Path, formats: Iterable[str] = FORMATS, text: bool = False, keep_failed_poses: bool = False
) -> dict[str, Path]:
    """Export a reconstruction folder to each of `formats`; returns {format: path written}.

    Frames whose camera fit failed (meta.json `pose_failed_frames`) are left out unless `keep_failed_poses`.
    """
    formats = check_formats(formats)
    folder = load_reconstruction_folder(root)
    check_export_targets(folder, formats)
    written: dict[str, Path] = {}
    for fmt in formats:
        try:
            if fmt == "colmap":
                written[fmt] = export_colmap(folder, text=text, keep_failed_poses=keep_failed_poses)
            else:
                written[fmt] = export_nerfstudio(folder, keep_failed_poses=keep_failed_poses)
        except OSError as err:
            if err.errno not in OUTPUT_ERRNOS:
                raise
            raise output_error(err, root, f"writing the {fmt} export", other=None) from err
    return written


def main(argv: list[str] | None = None, prog: str = "python -m endo3r.export.scene") -> dict[str, Path]:
    """CLI entry (see the module docstring); `prog` is the command as the user typed it (`endo3r export` passes its
    own), which its usage and error lines name."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Export an endo3r.reconstruct folder to COLMAP / nerfstudio.",
        epilog="Field-of-view mask: when the folder has one (fov_mask.png, the scope's black surround), the exports "
        "carry it (255 = keep, 0 = ignore): nerfstudio gets masks/<image> and a mask_path per frame of "
        "transforms.json (the colmap dataparser reads the same folder with --masks-path masks); COLMAP gets "
        "colmap/masks/<image>.png, for `colmap feature_extractor --ImageReader.mask_path OUT/colmap/masks`. "
        "Without a mask nothing of this is written.",
    )
    parser.add_argument("out_dir", type=Path, help="folder written by python -m endo3r.reconstruct (out=...)")
    parser.add_argument(
        "--to", default=",".join(FORMATS), help=f"comma-separated formats: {', '.join(FORMATS)} (default: all of them)"
    )
    parser.add_argument("--text", action="store_true", help="also write the COLMAP model as .txt files")
    parser.add_argument(
        "--keep-failed-poses",
        action="store_true",
        help="also export frames whose camera fit failed (meta.json pose_failed_frames; their T_wc is the previous "
        "frame's); left out by default",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    written: dict[str, Path] = {}

    def export() -> None:
        try:
            written.update(
                export_scene(args.out_dir, args.to.split(","), text=args.text, keep_failed_poses=args.keep_failed_poses)
            )
        except KeyboardInterrupt as err:  # every file of an export appears whole under its name, or not at all
            sigterm = isinstance(err, Terminated)
            how = "terminated (SIGTERM)" if sigterm else "interrupted"
            raise Stopped(f"{parser.prog}: {how}; rerun the same command to export again", sigterm=sigterm) from err

    # the exit statuses and one-line messages of every command (a full disk 1, a bad folder 2, Ctrl-C 130)
    status = run_guarded(export, parser.prog)
    if status:
        raise SystemExit(status)
    for fmt, path in written.items():
        print(f"{fmt}: wrote {path}")
    for line in mask_notes(args.out_dir, written):
        print(line)
    return written


def mask_notes(root: str | Path, written: dict[str, Path]) -> list[str]:
    """One line per export of `written` (from `export_scene(root, ...)`) that carries field-of-view masks: where they
    are and how to pass them on; none without a mask."""
    root = Path(root)
    notes = []
    if not (root / FOV_MASK_FILE).is_file():  # what the exporters wrote their masks from
        return notes
    if "nerfstudio" in written:
        notes.append(
            f"nerfstudio: field-of-view masks in {root / NERFSTUDIO_MASKS} (mask_path in transforms.json; for the "
            "colmap dataparser: --masks-path masks)"
        )
    if "colmap" in written:
        notes.append(
            f"colmap: field-of-view masks in {root / COLMAP_MASKS}: colmap feature_extractor {colmap_mask_hint(root)}"
        )
    return notes


if __name__ == "__main__":
    main(sys.argv[1:])
