"""Writing an online reconstruction to a folder, frame by frame, in bounded memory.

`ResultWriter` takes each `endo3r.reconstruct.FrameResult` as the stream produces it and writes its depth map
(npy + 16-bit png), its trajectory line (TUM, camera-to-world), optionally its input frame (images/) and a frame of
preview.mp4, and keeps either a uniformly thinned sample of its confident points or (with `voxel`) a `VoxelFusion` of
them; `close()` writes K.txt, the PLY and meta.json. `save_results` does all of it for an iterable of results. This is
the folder layout that `endo3r.export.scene` reads. OpenCV and numpy only (no torch).
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import logging
import math
import os
import re
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING

import cv2
import numpy as np

from endo3r.data._common import rotation_to_quat as rotation_to_quaternion
from endo3r.export.ply import write_ply
from endo3r.export.staging import (
    CARRY,
    CONTAINER,
    OUTPUT_ERRNOS,
    RUN,
    StagedFolder,
    is_output_error,
    output_error,
    restated_output_error,
)

if TYPE_CHECKING:  # the results' type only; endo3r.reconstruct imports this module
    from endo3r.reconstruct import FrameResult

logger = logging.getLogger(__name__)

__all__ = [
    "PREVIEW_CODECS",
    "UNITS_MM",
    "UNITS_MODEL",
    "ResultWriter",
    "VoxelFusion",
    "classify_entry",
    "codec_works",
    "output_names",
    "save_results",
]

PREVIEW_CODECS = ("avc1", "H264", "mp4v")
"""preview.mp4 fourccs in order of preference: H.264 plays in browsers and VS Code, MPEG-4 part 2 (mp4v) does not,
but every OpenCV build writes it (the pip wheels' FFmpeg often has no H.264 encoder)."""

UNITS_MM = "mm"
"""meta.json `units` of a folder written by a model known to be metric (its checkpoint records metric scale)."""
UNITS_MODEL = "model units: arbitrary scale, shared by every frame of this stream (not metric)"
"""meta.json `units` otherwise: lengths are consistent within the stream, but their scale is the network's own."""

_PNG_MAX = 65535  # the largest value of a 16-bit depth PNG; 0 is reserved for "no depth"

# A voxel's integer coordinates are packed into one int64 key, 21 bits per axis (offset to be non-negative), so that
# merging a frame into the grid is a sort and a binary search over plain integers instead of a row-wise np.unique.
_BITS = 21
_HALF = 1 << (_BITS - 1)  # coordinates must lie in [-_HALF, _HALF)
_MASK = (1 << _BITS) - 1


_FRAME_FILE = re.compile(r"^\d{6,}\.(npy|png)(\.tmp)?$")  # depth/ and images/ entries the writer names
_PREVIEW_PARTIAL = ".preview-partial.mp4"  # preview.mp4 until `close()` (an unfinished mp4 is unreadable)
# Top-level files of a run: the writer's, the command's (trajectory.png) and the exports' (transforms.json). A new
# run replaces the folder, and these go with the old run (its exports would pair its cameras with the new frames).
_RUN_FILES = frozenset(
    {"meta.json", "K.txt", "points.ply", "trajectory.txt", "preview.mp4", _PREVIEW_PARTIAL, "trajectory.png",
     "fov_mask.png", "transforms.json"}
)  # fmt: skip
_FRAME_DIRS = ("depth", "images")


def classify_entry(rel: PurePosixPath, kind: str) -> str:
    """Whether an entry of a previous run's folder is the run's (`staging.RUN`: replaced by the new run), a folder the
    run writes into (`CONTAINER`) or the user's (`CARRY`: kept): only names the writer, the reconstruct command
    and the exports write are a run's, as `_forget_previous_run` removed them before runs were staged.

    Args:
        rel: the entry's path relative to the folder.
        kind: "file", "dir" or "link".
    """
    from endo3r.export.scene import _MASK_FILE, COLMAP_MASKS, NERFSTUDIO_MASKS

    path, parent, name = rel.as_posix(), rel.parent.as_posix(), rel.name
    plain = name.removesuffix(".tmp")  # an interrupted write's temporary name
    if kind == "dir" and path in (*_FRAME_DIRS, NERFSTUDIO_MASKS, "colmap", "colmap/sparse", COLMAP_MASKS.as_posix()):
        return CONTAINER
    if parent == "." and kind != "dir" and plain in _RUN_FILES:
        return RUN
    if parent in _FRAME_DIRS and kind != "dir" and _FRAME_FILE.match(name):
        return RUN
    if parent in (NERFSTUDIO_MASKS, COLMAP_MASKS.as_posix()) and kind != "dir" and _MASK_FILE.match(name):
        return RUN
    if path == "colmap/images" and kind == "link":  # the COLMAP export's link to ../images
        return RUN
    if parent == "colmap/sparse" and name in ("0", "0.partial"):  # the COLMAP model (written whole, renamed)
        return RUN
    return CARRY


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """Silence OpenCV and FFmpeg while a codec is tried: a missing encoder prints errors (some straight to fd 2,
    past OpenCV's logger) that would read as a failure of the run rather than of one candidate codec."""
    cv_logging = getattr(getattr(cv2, "utils", None), "logging", None)
    level = cv_logging.getLogLevel() if cv_logging is not None else None
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        if cv_logging is not None:
            cv_logging.setLogLevel(cv_logging.LOG_LEVEL_SILENT)
        yield
    finally:
        if cv_logging is not None:
            cv_logging.setLogLevel(level)
        os.dup2(saved, 2)
        os.close(saved)


@functools.cache
def codec_works(fourcc: str) -> bool:
    """Whether this OpenCV writes an .mp4 with `fourcc`: a two-frame test video in a temporary folder (once per
    process and codec; opening the writer is not enough, as some builds open and then write nothing)."""
    frame = np.zeros((48, 64, 3), np.uint8)
    with tempfile.TemporaryDirectory(prefix="endo3r-codec-") as tmp, _quiet_opencv():
        path = os.path.join(tmp, "probe.mp4")
        video = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*fourcc), 5.0, (64, 48))
        if not video.isOpened():
            return False
        video.write(frame)
        video.write(frame)
        video.release()
        return os.path.isfile(path) and os.path.getsize(path) > 0


def output_names(meta: dict) -> list[str]:
    """The files and folders a `ResultWriter` wrote, from its meta dict (`close()`'s), for a command's summary line."""
    names = ["depth/", "trajectory.txt", "K.txt", "points.ply"] + (["preview.mp4"] if meta.get("preview") else [])
    names += (["images/"] if meta.get("images") else []) + (["fov_mask.png"] if meta.get("fov_mask") else [])
    return [*names, "meta.json"]


def _replace_bytes(path: Path, data: bytes, fsync: bool = False) -> None:
    """Write `data` to `path` through a temporary name and a rename, so `path` is never half-written.

    Per-frame files skip the fsync (an interrupted process cannot leave them half-written either way, and a sync per
    file would cost a live stream its frame rate); the files that finish a folder sync.
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
    except OSError as err:
        if err.filename is not None:
            raise
        # a failed write names no file (ENOSPC from write(2) or close(2)): the message would name none
        raise type(err)(err.errno, err.strerror, str(tmp)) from err
    os.replace(tmp, path)


def _kept_error(err: OSError, out: Path, kept: Path | None, finished: bool) -> OSError:
    """`err` (a failure to finish `out`) with where its frames went; same class and errno, marked a failed write of
    `out` (`restated_output_error`)."""
    if err.errno in OUTPUT_ERRNOS and not finished:  # the swap's own errors name their step already
        err = output_error(err, out, "writing the run's closing files")
    if kept is None:  # the rename failed too: the staging folder stays, for the next run's recovery to keep
        where = "its frames are left in its staging folder beside it"
    elif finished:
        where = f"the finished run is kept in {kept} (move it to {out} once that can be replaced)"
    else:
        where = f"its frames are kept in {kept}"
    return restated_output_error(err, out, f"{err}; {out} is as it was, and {where}")


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _png_bytes(image: np.ndarray, path: Path) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the image as PNG")
    return buf.tobytes()


def _pack(coords: np.ndarray) -> np.ndarray:
    """(N, 3) int64 voxel coordinates in [-_HALF, _HALF) -> (N,) int64 keys (ordered as the rows lexicographically)."""
    o = coords + _HALF
    return (o[:, 0] << (2 * _BITS)) | (o[:, 1] << _BITS) | o[:, 2]


def _unpack(keys: np.ndarray) -> np.ndarray:
    """(N,) int64 keys -> (N, 3) int64 voxel coordinates (inverse of `_pack`)."""
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1) - _HALF


def _reduce(
    keys: np.ndarray, sums: np.ndarray, views: np.ndarray, views_op: np.ufunc
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge rows with equal keys.

    Args:
        keys: (N,) int64.
        sums: (N, C) float64, added over equal keys.
        views: (N,) int64 frame counts, combined over equal keys by `views_op`: np.add for rows of different frames,
            np.maximum for coarsened children (whose frames may be the same ones).

    Returns:
        Sorted unique keys (M,), their sums (M, C) and views (M,).
    """
    if not len(keys):
        return keys, sums, views
    order = np.argsort(keys)  # the order within equal keys only changes float rounding of the sums
    k = keys[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    return k[starts], np.add.reduceat(sums[order], starts, axis=0), views_op.reduceat(views[order], starts)


def _frame_voxels(keys: np.ndarray, xyz: np.ndarray, rgb: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One frame's points reduced to its voxels: sorted unique keys (M,) and sums (M, 7) of w*xyz, w*rgb, w.

    The hot path of `VoxelFusion.add`: one sort of the keys, then a bincount per sum (cheaper than permuting an
    (N, 7) array for `np.add.reduceat`).
    """
    order = np.argsort(keys)
    k = keys[order]
    step = np.r_[True, k[1:] != k[:-1]]
    inv = np.empty(len(keys), np.intp)
    inv[order] = np.cumsum(step) - 1
    m = int(inv.max()) + 1
    sums = np.empty((m, 7), np.float64)
    for j in range(3):
        sums[:, j] = np.bincount(inv, xyz[:, j] * w, minlength=m)
        sums[:, 3 + j] = np.bincount(inv, rgb[:, j] * w, minlength=m)
    sums[:, 6] = np.bincount(inv, w, minlength=m)
    return k[step], sums


# Half of the 26 neighbour offsets (one of each +-d pair), as key differences: a neighbour found through +d is also
# the voxel's own neighbour through -d, so each pair is searched once and counted for both.
_NEIGHBOR_OFFSETS = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)],
    np.int64,
)


def neighbor_counts(keys: np.ndarray) -> np.ndarray:
    """How many of each voxel's 26 neighbours are among `keys`.

    Adding a packed offset to a key is adding it to the coordinates as long as no field leaves 0..2^21-1: the
    occupied coordinates lie in (-_HALF, _HALF) (`VoxelFusion.add` drops the rest), so a field can only step to
    2^21 (carrying into the next field, or into the sign bit for x) or to 0 from 1, and both carried results are keys
    of coordinate -_HALF, which no voxel has.

    Args:
        keys: (M,) sorted unique int64 voxel keys (`_pack`) of coordinates in (-_HALF, _HALF).

    Returns:
        (M,) int64 counts in 0..26.
    """
    counts = np.zeros(len(keys), np.int64)
    if len(keys) < 2:
        return counts
    last = len(keys) - 1
    for dx, dy, dz in _NEIGHBOR_OFFSETS:
        q = keys + ((dx << (2 * _BITS)) + (dy << _BITS) + dz)  # sorted as the keys are: the search walks forward
        pos = np.minimum(np.searchsorted(keys, q), last)
        found = keys[pos] == q
        counts += found
        counts[pos[found]] += 1  # keys are unique, so a neighbour is hit once per offset
    return counts


def check_point_options(
    conf_thresh: float | None,
    voxel: float | None,
    min_views: int,
    min_neighbors: int,
    *,
    prog: str,
    names: dict[str, str] | None = None,
) -> None:
    """ValueError for a points.ply option out of its range, as "<prog>: <name>=<value>: expected ...", where `names`
    maps conf_thresh, voxel, min_views and min_neighbors to what the caller calls them (reconstruct's ply_voxel).
    `voxel` None is no fusion, which the voxel filters need; `conf_thresh` None is a caller without one
    (`VoxelFusion`). The one place these ranges live: reconstruct checks them before its model loads, the writer
    and the fusion again for their own callers."""
    name = {key: key for key in ("conf_thresh", "voxel", "min_views", "min_neighbors")} | (names or {})
    if conf_thresh is not None and not (math.isfinite(conf_thresh) and conf_thresh >= 0):
        # NaN would keep no point and make meta.json invalid JSON
        raise ValueError(
            f"{prog}: {name['conf_thresh']}={conf_thresh}: expected a number >= 0 (the model's confidence is >= 1, "
            "so a value below 1 keeps every finite point; the default 1.5 drops the least confident)"
        )
    if voxel is not None and not (math.isfinite(voxel) and voxel > 0):
        raise ValueError(
            f"{prog}: {name['voxel']}={voxel}: expected a positive voxel size (model units, e.g. mm for a metric "
            "model) or null (every confident point, no fusion)"
        )
    if min_views < 1:
        raise ValueError(f"{prog}: {name['min_views']}={min_views}: expected >= 1 (frames a voxel was seen in)")
    if not 0 <= min_neighbors <= 26:
        raise ValueError(
            f"{prog}: {name['min_neighbors']}={min_neighbors}: expected 0..26 (occupied voxels among a voxel's 26 "
            "neighbours; 0 = off)"
        )
    for key, value, off in (("min_views", min_views, 1), ("min_neighbors", min_neighbors, 0)):
        if voxel is None and value != off:
            raise ValueError(
                f"{prog}: {name[key]}={value} filters voxels: it needs {name['voxel']}=<size> (null keeps every point)"
            )


class VoxelFusion:
    """One point per occupied voxel: the weighted mean of the points (and colours) that fell into it.

    Each voxel keeps running sums of w*xyz, w*rgb and w (float64) and the number of frames that hit it, in a table
    sorted by voxel key; memory grows with the number of occupied voxels (72 bytes each), not with frames.
    A frame is reduced to its voxels first, then added in place to the voxels the table already has; voxels new to
    the table wait in a pending list that is merged in once it holds a quarter of the table (amortised O(1) per new
    voxel). When the occupied voxels would exceed `max_voxels`, the grid is coarsened: the voxel size doubles, the
    sums of each 2x2x2 block are merged (exactly what a grid started at the coarser size would hold, since
    floor(floor(p/v)/2) = floor(p/2v)), and a warning names the new size; it repeats until the grid fits.

    Args:
        voxel: edge length of a voxel, in the points' units (mm for a metric model).
        max_voxels: the most voxels ever held after an `add`.
        min_views: voxels hit by fewer frames are left out of `result()` (1 = keep all). After coarsening, a voxel's
            count is the largest of its children's (a lower bound: a frame seen in two children is one view).
        min_neighbors: a radius outlier filter at `result()` time: voxels with fewer occupied voxels among their 26
            neighbours are left out (0 = off). Neighbours are counted among the voxels that pass `min_views`, in one
            pass (a voxel dropped here still counted for its neighbours). An isolated flying pixel keeps a voxel of
            its own, while tissue occupies connected voxels: inside a surface patch a voxel has 8 or more neighbours.
        min_merge: pending voxels are merged into the table once they number more than max(table / 4, min_merge);
            only speed depends on it.
    """

    def __init__(
        self,
        voxel: float,
        max_voxels: int = 2_000_000,
        min_views: int = 1,
        min_merge: int = 1 << 16,
        min_neighbors: int = 0,
    ):
        if voxel is None:  # check_point_options takes None for no fusion, which a fusion cannot be
            raise ValueError("VoxelFusion: voxel=None: expected a positive voxel size")
        check_point_options(None, voxel, int(min_views), int(min_neighbors), prog="VoxelFusion")
        if int(max_voxels) < 1:
            raise ValueError(f"VoxelFusion: max_voxels must be >= 1, got {max_voxels!r}")
        self.min_neighbors = int(min_neighbors)
        self.dropped_isolated = 0  # voxels the last `result()` left out for too few neighbours
        self.voxel = float(voxel)
        self.requested_voxel = float(voxel)
        self.max_voxels, self.min_views, self.min_merge = int(max_voxels), int(min_views), int(min_merge)
        self.dropped_far = 0  # points beyond the grid's range, dropped (see `add`)
        self.coarsened: list[dict] = []  # one entry per doubling: frame, voxel, voxels_before, voxels_after
        self.frames = 0
        self._keys = np.empty(0, np.int64)  # sorted, unique
        self._sums = np.empty((0, 7), np.float64)  # w*x, w*y, w*z, w*r, w*g, w*b, w
        self._views = np.empty(0, np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # keys absent from self._keys
        self._n_pending = 0

    @property
    def occupied(self) -> int:
        """Voxels held (an upper bound while pending voxels of different frames may coincide; exact after a merge)."""
        return len(self._keys) + self._n_pending

    def add(self, xyz: np.ndarray, rgb: np.ndarray, weight: np.ndarray, frame: int | None = None) -> None:
        """Fuse one frame's points.

        Args:
            xyz: (N, 3) float positions.
            rgb: (N, 3) uint8 colours.
            weight: (N,) float weights (the confidence); points with a non-positive or non-finite weight or position
                carry no information and are skipped.
            frame: the frame's index, for messages and the coarsening record.
        """
        xyz, weight, rgb = np.asarray(xyz), np.asarray(weight, np.float64), np.asarray(rgb)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape or weight.shape != xyz.shape[:1]:
            raise ValueError(
                f"VoxelFusion.add (frame {frame}): expected xyz (N, 3), rgb (N, 3), weight (N,); "
                f"got {xyz.shape}, {rgb.shape}, {weight.shape}"
            )
        self.frames += 1
        if not (np.isfinite(xyz).all() and np.isfinite(weight).all() and (weight > 0).all()):  # else skip the masks
            ok = np.isfinite(xyz).all(1) & np.isfinite(weight) & (weight > 0)
            xyz, rgb, weight = xyz[ok], rgb[ok], weight[ok]
        if not len(xyz):
            return
        xyz = xyz.astype(np.float64)
        # x * (1/v) rather than x / v: the same floor for the doubled size as floor(.)/2, halving being exact
        coords = np.floor(xyz * (1.0 / self.voxel))
        far = np.abs(coords).max(1) >= _HALF
        if far.any():
            # A point that far from the scene is a wild prediction: it must not stop a long video (it is dropped and
            # counted), but a grid too fine for the whole scene says so.
            logger.warning(
                "VoxelFusion (frame %d): %d point(s) more than %d voxels of %g from the origin (e.g. %s), beyond the "
                "voxel grid's range, dropped; use a larger voxel size if the scene really is that large",
                frame, int(far.sum()), _HALF, self.voxel, xyz[far][0].tolist(),
            )  # fmt: skip
            self.dropped_far += int(far.sum())
            xyz, rgb, weight, coords = xyz[~far], rgb[~far], weight[~far], coords[~far]
            if not len(xyz):
                return
        keys, sums = _frame_voxels(_pack(coords.astype(np.int64)), xyz, rgb, weight)
        views = np.ones(len(keys), np.int64)
        pos = np.searchsorted(self._keys, keys)
        hit = self._keys[np.minimum(pos, len(self._keys) - 1)] == keys if len(self._keys) else np.zeros(len(keys), bool)
        self._sums[pos[hit]] += sums[hit]  # keys are unique within the frame, so no index repeats
        self._views[pos[hit]] += 1
        new = ~hit
        if new.any():
            self._pending.append((keys[new], sums[new], views[new]))
            self._n_pending += int(new.sum())
        if self.occupied > self.max_voxels:
            self._dedupe_pending()  # pending voxels of different frames may coincide: count them exactly first
            if self.occupied > self.max_voxels:
                self._merge()
                self._coarsen(frame)
        elif self._n_pending > max(len(self._keys) // 4, self.min_merge):
            self._merge()

    def _dedupe_pending(self) -> None:
        if len(self._pending) > 1:  # pending rows come from different frames: a voxel's views add up
            merged = _reduce(*(np.concatenate(a) for a in zip(*self._pending, strict=True)), np.add)
            self._pending, self._n_pending = [merged], len(merged[0])

    def _merge(self) -> None:
        """Move the pending voxels into the sorted table (they are disjoint from it by construction)."""
        if not self._pending:
            return
        self._dedupe_pending()
        keys, sums, views = self._pending[0]
        at = np.searchsorted(self._keys, keys)
        self._keys = np.insert(self._keys, at, keys)
        self._sums = np.insert(self._sums, at, sums, axis=0)
        self._views = np.insert(self._views, at, views)
        self._pending, self._n_pending = [], 0

    def _coarsen(self, frame: int | None) -> None:
        while len(self._keys) > self.max_voxels:
            before = len(self._keys)
            coords = _unpack(self._keys)
            # Only a grid whose coordinates are all 0 or -1 can never merge; sparse voxels (each alone in its 2x2x2
            # block) merge nothing in one doubling but do in a later one.
            if coords.min() >= -1 and coords.max() <= 0:
                raise ValueError(f"VoxelFusion: cannot fit {before} voxels into max_voxels={self.max_voxels}")
            self._keys, self._sums, self._views = _reduce(_pack(coords // 2), self._sums, self._views, np.maximum)
            self.voxel *= 2.0
            self.coarsened.append(
                {"frame": frame, "voxel": self.voxel, "voxels_before": before, "voxels_after": len(self._keys)}
            )
            logger.warning(
                "voxel grid: %d voxels > max %d at frame %s; coarsened to voxel size %g (%d voxels)",
                before, self.max_voxels, frame, self.voxel, len(self._keys),
            )  # fmt: skip

    def result(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The fused cloud.

        Returns:
            xyz (M, 3) float32 weighted means, rgb (M, 3) uint8 weighted mean colours, and the number of voxels left
            out for being seen by fewer than `min_views` frames. Voxels are in key order (x, then y, then z index).
            Those left out for fewer than `min_neighbors` neighbours are counted in `dropped_isolated`.
        """
        self._merge()
        keep = self._views >= self.min_views
        self.dropped_isolated = 0
        if self.min_neighbors > 0:
            seen = np.flatnonzero(keep)
            isolated = neighbor_counts(self._keys[seen]) < self.min_neighbors
            keep[seen[isolated]] = False
            self.dropped_isolated = int(isolated.sum())
        sums = self._sums[keep]
        w = sums[:, 6:7]
        xyz = (sums[:, :3] / w).astype(np.float32)
        rgb = np.clip(np.rint(sums[:, 3:6] / w), 0, 255).astype(np.uint8)
        return xyz, rgb, int((~keep).sum()) - self.dropped_isolated


def _check_previous_layout(out: Path) -> None:
    """Refuse a folder whose entries at the writer's names have the wrong type: carried over, they would collide with
    the new run's files (and a rerun must not drop them)."""
    for name in _FRAME_DIRS:
        if os.path.lexists(out / name) and not (out / name).is_dir():
            raise ValueError(
                f"{out / name}: is a file; out= must have {name}/ as a folder (a previous run's) or not at all"
            )
    for name in _RUN_FILES:
        if (out / name).is_dir():
            raise ValueError(f"{out / name}: is a folder; the reconstruction writes a file of that name into out=")


class _RefusedClose(ValueError):
    """`ResultWriter.close()` refusing the call itself (no frame written, `extra` clashing): the one ValueError
    that gives the run up, unlike one raised while finishing it (e.g. by `write_ply`)."""


class ResultWriter:
    """Writes a reconstruction frame by frame, so memory does not grow with the video.

    Per frame: depth/{i:06d}.npy (float32, exact) and .png (uint16, `depth = png / depth_png_scale`), a line of
    trajectory.txt (TUM: t tx ty tz qx qy qz qw, camera-to-world). On `close()`: K.txt, points.ply (confident
    points of every `ply_stride`-th pixel, at most `max_points`, a uniform sample of them beyond that) and
    meta.json. The PNG scale is fixed by the first frame that has a depth (finite and positive: its 99.9th depth
    percentile maps to 1/`png_headroom` of the range), since later frames are not known yet; deeper values are 0 in
    the PNG only. With `preview`, preview.mp4 shows each input beside its depth (turbo colour map over that frame's
    1st-99th percentile range, so colours mean the same depth in every frame). With `images`, images/{i:06d}.png
    holds each input frame as the model saw it (RGB at the model resolution, the one K belongs to), so
    `endo3r.export.scene` can hand the folder to COLMAP / nerfstudio / Gaussian-splatting tools.

    With `voxel` (a size in model units, e.g. mm) points.ply holds instead one point per occupied voxel, the
    confidence-weighted mean of the confident points (and colours) that fell into it (`VoxelFusion`, `fusion`): a
    long video's repeated views of the same tissue average out its depth noise instead of piling up. At most
    `max_points` voxels are held; beyond that the grid is coarsened by 2 (logged, and listed in meta.json).
    `min_views` (voxel mode only) leaves out voxels seen by fewer frames, and `min_neighbors` (voxel mode only, 0 =
    off) those with fewer occupied voxels among their 26 neighbours: isolated outliers (flying pixels). meta.json
    counts the voxels each left out. Without `voxel` the output is what it always was.

    A frame whose camera fit failed (`FrameResult.pose_ok` False: its T_wc carried over from the previous frame) keeps
    its line in trajectory.txt and its depth files, so every frame index stays in every per-frame file, but it is
    listed in meta.json `pose_failed_frames` and gives no point to points.ply (PnP failing on a pointmap says it fits
    no camera under K: a prediction not to fuse). Depth PNGs hold 0 ("no depth") wherever the depth is not finite,
    not positive or deeper than the PNG range; meta.json counts the last (`depth_png_overflow_px`), with a warning at
    the first frame that has any. Only finite points reach points.ply. meta.json `units` says what a length is: mm for
    a `metric` model, else `UNITS_MODEL`.

    The run is written into `folder`, a hidden staging folder beside `out` (`endo3r.export.staging`), and `close()`
    swaps it in whole: until then `out` keeps what it held (a previous run stays complete, viewable and exportable),
    and a run that fails at a frame (or `abort()`) leaves `out` as it was and removes its staging folder; one whose
    `close()` fails keeps its frames beside `out` (`.<name>.unfinished-<tag>`: every frame has run), as does one
    given up with `keep_written` after a full disk at a frame (the frames before it). A previous run's
    files and exports go with it; entries of `out` the run does not write (`classify_entry`) are carried over into
    the new folder. Every file appears whole under its final name, and meta.json, written last by `close()`, marks
    the folder finished. A second writer into the same `out` while one is running is refused (ValueError).
    """

    def __init__(
        self,
        out: str | Path,
        conf_thresh: float = 1.5,
        ply_stride: int = 2,
        fps: float = 1.0,
        max_points: int = 2_000_000,
        png_headroom: float = 4.0,
        seed: int = 0,
        preview: bool = True,
        images: bool = True,
        voxel: float | None = None,
        min_views: int = 1,
        min_neighbors: int = 0,
        metric: bool = False,
        own: tuple[str, ...] = (),
    ):
        check_point_options(conf_thresh, voxel, min_views, min_neighbors, prog="ResultWriter")
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"ResultWriter: fps must be a positive frame rate (trajectory t = index / fps), got {fps}")
        self.fusion = None if voxel is None else VoxelFusion(voxel, max_points, min_views, min_neighbors=min_neighbors)
        self.out = Path(out)
        _check_previous_layout(self.out)
        bad = [name for name in own if not name or "/" in name or name in (".", "..")]
        if bad:
            raise ValueError(f"ResultWriter: own= takes top-level names of `out`, got {bad}")
        self.own = frozenset(own)
        """Further top-level names the caller writes into `folder` (the demo's frames/, summary.json): the run's,
        replaced with the rest of a previous run rather than carried over as the user's."""
        self._staging = StagedFolder(self.out)
        self.folder = self._staging.path
        """Where the run is being written: the staging folder until `close()`, then `out`."""
        self.kept: Path | None = None
        """Where a `close()` that failed kept the frames (`.<name>.unfinished-<tag>`), else None."""
        logger.info("%s: writing into %s until the run finishes (then it replaces %s)", self.out, self.folder,
                    self.out)  # fmt: skip
        (self.folder / "depth").mkdir()
        self.images = bool(images)
        self._fov_mask: np.ndarray | None = None  # the last frame's (H, W) bool field of view (the widest)
        if self.images:
            (self.folder / "images").mkdir()
        self._adding: int | None = None  # index of a frame whose files are being written (see `close`)
        self.conf_thresh, self.ply_stride, self.fps = conf_thresh, ply_stride, fps
        self.max_points, self.png_headroom = int(max_points), float(png_headroom)
        self._rng = np.random.default_rng(seed)
        self._traj = open(self.folder / "trajectory.txt", "w", newline="\n")
        self._traj_bytes = 0  # the length of trajectory.txt's complete lines (ASCII: characters are bytes)
        self._written: tuple[int, int] | None = None  # the first and the last index of the frames written
        self._pts: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self._n_pts = 0  # points currently held
        self._keep_p = 1.0  # probability with which every offered point is held
        self.scale: float | None = None
        self.K: np.ndarray | None = None
        self.frames = 0
        self.image_size_hw: tuple[int, int] | None = None
        self.preview = preview
        self.preview_codec: str | None = None  # the fourcc preview.mp4 is written with (see `_open_preview`)
        self._video = None
        self._range: tuple[float, float] | None = None
        self.units = UNITS_MM if metric else UNITS_MODEL
        self.pose_failed: list[int] = []  # indices of frames whose camera fit failed (FrameResult.pose_ok False)
        self.depth_png_overflow_px = 0  # finite or +inf depths too deep for the PNG range, written as 0
        self.depth_png_nonpositive_px = 0  # depths <= 0 (also -inf), written as 0

    def _frame_paths(self, index: int) -> list[Path]:
        paths = [self.folder / "depth" / f"{index:06d}.npy", self.folder / "depth" / f"{index:06d}.png"]
        return paths + ([self.folder / "images" / f"{index:06d}.png"] if self.images else [])

    def add(self, r: FrameResult) -> None:
        """Write one frame's depth and camera, and offer its confident points to the point cloud.

        Each file appears whole under its final name (temporary name, rename); the trajectory line comes after the
        frame's files, so a frame counts (`frames`, a trajectory line) only once all its files exist. A full disk,
        a read-only file system or a lost write permission is an OSError (its errno kept) naming `out` and the frame.
        """
        try:
            self._add(r)
        except OSError as err:
            if err.errno not in OUTPUT_ERRNOS:
                raise
            raise output_error(self._in_run(err), self.out, f"writing frame {r.index}") from err

    def _in_run(self, err: OSError) -> OSError:
        """`err` with its file named as in the run's folder (depth/000003.png): the staging path it names is gone
        once the folder is kept or removed."""
        name = err.filename
        if not isinstance(name, str) or not Path(name).is_relative_to(self.folder):
            return err
        return type(err)(err.errno, err.strerror, Path(name).relative_to(self.folder).as_posix())

    def _add(self, r: FrameResult) -> None:
        if self.K is None:
            self.K, self.image_size_hw = r.K, tuple(r.depth.shape)
        if self.scale is None:
            # the first frame with a depth fixes the PNG scale and the preview's colour range: a frame without any (a
            # black frame before the scope sees tissue) would fix made-up ones that later depths overflow; its own PNG
            # is all 0 whatever the scale
            finite = r.depth[np.isfinite(r.depth)]
            usable = finite[finite > 0]  # a non-positive depth is no depth: it must not set either range
            if usable.size:
                lo, hi, top = (float(v) for v in np.percentile(usable, [1, 99, 99.9]))
                self.scale = _PNG_MAX / max(top * self.png_headroom, 1e-6)
                if self.preview:  # meta.json records a preview range only for a preview
                    self._range = (lo, max(hi, lo + 1e-6))
        self._adding = r.index
        npy_path, png_path, *image_path = self._frame_paths(r.index)
        _replace_bytes(npy_path, _npy_bytes(r.depth.astype(np.float32)))
        png = self._depth_png(r)
        _replace_bytes(png_path, _png_bytes(png, png_path))
        if image_path:
            _replace_bytes(image_path[0], _png_bytes(cv2.cvtColor(r.image, cv2.COLOR_RGB2BGR), image_path[0]))
        if self.preview:
            self._write_preview(r)
        q, t = rotation_to_quaternion(r.T_wc[:3, :3]), r.T_wc[:3, 3]
        line = f"{r.index / self.fps:.6f} " + " ".join(f"{v:.9g}" for v in (*t, *q)) + "\n"
        self._traj.write(line)
        self._traj.flush()
        self._traj_bytes += len(line)
        self.frames += 1
        self._written = (r.index if self._written is None else self._written[0], r.index)
        self._adding = None
        self._fov_mask = r.fov  # masks only grow: the last is the widest (its inside fraction is taken at close)
        if not r.pose_ok:
            if not self.pose_failed:  # once: a bad stretch of video fails many frames in a row
                logger.warning(
                    "frame %d: its camera fit failed (T_wc carried over from the previous frame); such frames are "
                    "listed in meta.json pose_failed_frames and give no points to points.ply", r.index,
                )  # fmt: skip
            self.pose_failed.append(int(r.index))
            return
        s = self.ply_stride
        pts = r.pts3d_world[::s, ::s]
        # confidence alone is not enough: a NaN / inf point would reach points.ply and COLMAP's points3D
        keep = (r.conf[::s, ::s] > self.conf_thresh) & np.isfinite(pts).all(-1)
        if self.fusion is None:
            self._offer(pts[keep], r.image[::s, ::s][keep])
        else:
            conf = r.conf[::s, ::s]
            self.fusion.add(pts[keep], r.image[::s, ::s][keep], conf[keep], frame=r.index)

    def _depth_png(self, r: FrameResult) -> np.ndarray:
        """(H, W) uint16 `depth * depth_png_scale`, 0 where the depth is not finite, not positive or too deep.

        The scale is fixed by the first frame with a depth, so a later frame can be deeper than the range: clipping it
        to 65535 would read back as a wrong but valid-looking depth, so it becomes 0 ("no depth"), is counted and
        warned about once. Before that frame no depth is positive and finite, so any scale writes all 0.
        """
        scale = self.scale if self.scale is not None else _PNG_MAX / max(self.png_headroom, 1e-6)
        z = np.asarray(r.depth, np.float64) * scale  # float64: a huge float32 depth must not overflow to inf
        with np.errstate(invalid="ignore"):  # NaN compares False: counted in neither, written as 0
            over = z > _PNG_MAX  # +inf included
            nonpositive = z <= 0  # -inf included
        valid = np.isfinite(z) & ~over & ~nonpositive
        n_over = int(over.sum())
        if n_over and not self.depth_png_overflow_px:
            logger.warning(
                "frame %d: %d pixel(s) deeper than the depth PNGs' range (depth %.6g, fixed by the first frame with a "
                "depth at %g x its 99.9th percentile) are 0 in depth/*.png (counted in meta.json "
                "depth_png_overflow_px); the .npy files hold their values; a larger png_headroom widens the range",
                r.index, n_over, _PNG_MAX / scale, self.png_headroom,
            )  # fmt: skip
        self.depth_png_overflow_px += n_over
        self.depth_png_nonpositive_px += int(nonpositive.sum())
        return np.rint(np.where(valid, z, 0.0)).astype(np.uint16)

    def _offer(self, pts: np.ndarray, cols: np.ndarray) -> None:
        # Every confident point ever offered is held with the same probability `_keep_p`: new points are thinned to
        # it, and when the cloud outgrows twice `max_points` all held points are thinned to `max_points` (and
        # `_keep_p` with them). The slack makes the thinning amortised O(1) per point: thinning back to the cap on
        # every frame once it is reached re-samples the whole cloud per frame (0.17 s at 2M points).
        if self._keep_p < 1.0:
            take = self._rng.random(len(pts)) < self._keep_p
            pts, cols = pts[take], cols[take]
        self._pts.append(pts.astype(np.float32))
        self._cols.append(cols)
        self._n_pts += len(pts)
        if self._n_pts > 2 * self.max_points:
            self._thin()

    def _thin(self) -> None:
        """Keep a uniform random subset of exactly `max_points` of the held points."""
        P, C = np.concatenate(self._pts), np.concatenate(self._cols)
        take = np.sort(self._rng.choice(len(P), size=self.max_points, replace=False))
        self._keep_p *= self.max_points / len(P)
        self._pts, self._cols, self._n_pts = [P[take]], [C[take]], self.max_points

    def _write_preview(self, r: FrameResult) -> None:
        if self._video is None:
            self._video, self.preview_codec = self._open_preview(r.depth.shape)
            if self._video is None:
                logger.warning(
                    "%s: OpenCV cannot write any of %s video here; no preview", self.out / "preview.mp4",
                    "/".join(PREVIEW_CODECS),
                )  # fmt: skip
                self.preview = False
                return
        # the range is fixed in `add` with the PNG scale; no depth yet: the frame is drawn all far whatever the range
        lo, hi = self._range or (0.0, 1.0)
        d = np.nan_to_num(r.depth.astype(np.float64), nan=hi, posinf=hi, neginf=lo)
        grey = np.clip(255.0 * (d - lo) / (hi - lo), 0, 255).astype(np.uint8)
        colour = cv2.applyColorMap(255 - grey, cv2.COLORMAP_TURBO)  # near = red, far = blue
        self._video.write(np.hstack([cv2.cvtColor(r.image, cv2.COLOR_RGB2BGR), colour]))

    def _open_preview(self, size_hw: tuple[int, int]) -> tuple[cv2.VideoWriter | None, str | None]:
        """A video writer for the preview (input | depth side by side) with the first of `PREVIEW_CODECS` that this
        OpenCV writes and that opens at the preview's size (H.264 encoders refuse some sizes), and its fourcc."""
        h, w = size_hw
        path = str(self.folder / _PREVIEW_PARTIAL)  # renamed to preview.mp4 once finished
        for fourcc in PREVIEW_CODECS:
            if not codec_works(fourcc):
                continue
            with _quiet_opencv():
                video = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*fourcc), max(self.fps, 1.0), (2 * w, h))
            if video.isOpened():
                if fourcc != PREVIEW_CODECS[0]:
                    logger.info("%s: written as %s (this OpenCV has no %s encoder)", self.out / "preview.mp4",
                                fourcc, "/".join(PREVIEW_CODECS[: PREVIEW_CODECS.index(fourcc)]))  # fmt: skip
                return video, fourcc
            video.release()
        Path(path).unlink(missing_ok=True)
        return None, None

    def close(self, interrupted: bool = False, extra: dict | None = None) -> dict:
        """Finish the files and swap the folder in as `out`; returns the meta dict (also written as meta.json, last:
        it marks a finished folder).

        If finishing fails (a full disk, an `out` that cannot be renamed aside, a second Ctrl-C), `out` is left as it
        was and the frames are not removed: the staging folder is kept, renamed `.<name>.unfinished-<tag>` beside
        `out` (`kept` holds its path, which is logged), since every frame has run by now and a live session cannot
        be recorded again. With meta.json written (only the swap failed) it is a finished run, to be moved into place
        by hand. An OSError is raised again with that path in its message; any other error (a ValueError of a closing
        file included) is raised again as it was. Only a refused call (ValueError: no frame was written, `extra` names
        a writer's entry) gives the run up as `abort` does.

        Args:
            interrupted: the stream was stopped early (e.g. Ctrl-C on a live source); the frames written so far
                make a complete folder, and a frame whose files an interruption cut short is removed.
            extra: further meta.json entries from the caller (what the writer cannot know, e.g. the source's
                frame counts); they may not replace the writer's own.
        """
        meta = None
        try:
            meta = self._finish(interrupted, extra or {})
            self._staging.commit(self._classify)
        except _RefusedClose:  # no frame written, or `extra` clashing: nothing of a run to keep
            self.abort()
            raise
        except BaseException as err:
            self._release()
            if self._staging.in_place:  # the stop came after the swap: the run is out= now, nothing to keep aside
                self.folder = self.out
                raise
            self.kept = self._staging.keep_unfinished(finished=meta is not None)
            if isinstance(err, OSError):
                raise _kept_error(err, self.out, self.kept, finished=meta is not None) from err
            raise
        self.folder = self.out
        return meta

    def _classify(self, rel: PurePosixPath, kind: str) -> str:
        """`classify_entry`, with the caller's `own` names (and all below them) the run's."""
        return RUN if rel.parts[0] in self.own else classify_entry(rel, kind)

    def abort(self) -> None:
        """Give the run up: its staging folder is removed and `out` keeps what it held before (e.g. the previous
        run, whole). For a run that failed; `close()` finishes one that was interrupted. A no-op after `close()`."""
        self._release()
        self._staging.discard()

    def keep_written(self, err: OSError) -> OSError:
        """Give the run up after `add` failed to write `out` (`err`: a full disk, a quota, a read-only file system)
        but keep the frames written before it: a live session's cannot be had again, and finishing the run
        (points.ply, meta.json) needs the space the disk has not. The frame `err` cut short is removed, the
        preview of the frames before it becomes preview.mp4 if its video was finished (removed if not), K.txt is
        written if it fits (the depth maps need it to become points), and the staging folder is renamed
        `.<name>.unfinished-<tag>` beside `out` (`kept`; no run removes that name): an incomplete run, without
        points.ply or meta.json, that `view` and `export` do not read. `out` is as it was. Without a frame written
        there is nothing to keep: the run is given up as `abort` does.

        Returns:
            `err` with `out`, the frames kept and where, its class and errno kept (a failed write of `out`), for the
            caller to raise.
        """
        if self._written is None:
            self.abort()
            return err
        has_preview = self._keep_preview()
        with contextlib.suppress(OSError):  # a read-only disk keeps the half frame too: the whole ones still count
            self._drop_half_frame()
        k_text = io.StringIO()
        np.savetxt(k_text, self.K)
        try:
            _replace_bytes(self.folder / "K.txt", k_text.getvalue().encode(), fsync=True)
            has_k = True
        except OSError:  # no room even for K: the frames are kept without it
            with contextlib.suppress(OSError):
                (self.folder / "K.txt.tmp").unlink(missing_ok=True)
            has_k = False
        self.kept = self._staging.keep_unfinished()
        if self.kept is None:  # the rename failed too (a read-only disk): the next run's recovery keeps the folder
            where = "left in its staging folder beside it"
        else:
            where = f"kept in {self.kept}"
        files = ["depth/"] + ["images/"] * self.images + ["trajectory.txt"] + ["preview.mp4"] * has_preview
        files = ", ".join(files) + (" and K.txt" if has_k else "")
        first, last = self._written
        frames = f"the frame written before it ({first}) is" if first == last else (
            f"the {self.frames} frames written before it ({first}-{last}) are"
        )  # fmt: skip
        return restated_output_error(
            err, self.out, f"{err}; {self.out} is as it was, and {frames} {where}, unfinished ({files}; no points.ply "
            "or meta.json)",
        )  # fmt: skip

    def give_up(self, err: BaseException) -> BaseException:
        """Give the run up after `err` stopped it at a frame; returns what the caller raises (`raise
        writer.give_up(err)`). A failed write of `out` (`is_output_error`: a full disk, a read-only one) keeps the
        frames written before it (`keep_written`; its error is returned, caused by `err`), since a live session's
        frames cannot be had again; any other error removes the run as `abort` does, `err` returned as it is."""
        if not (isinstance(err, OSError) and is_output_error(err)):
            self.abort()  # now, so that its log line comes before the error; `out` keeps what it held
            return err
        restated = self.keep_written(err)
        if restated is not err:
            restated.__cause__ = err  # as `raise ... from err` would: the OS's own words stay in the traceback
        return restated

    def _keep_preview(self) -> bool:
        """Release the writers (`_release`) and keep the preview of the frames so far as preview.mp4 if the video
        writer finished it: a full disk cuts the mp4 short (its index, written last, missing), which no player opens.
        Returns whether preview.mp4 is kept; an unfinished one is removed."""
        had_video = self._video is not None
        try:
            self._release()
            finished = had_video
        except cv2.error:  # the trajectory file is closed before the video, so only the video is left open
            self._video, finished = None, False
        partial = self.folder / _PREVIEW_PARTIAL
        if finished:
            capture = cv2.VideoCapture(str(partial))
            finished = capture.isOpened() and capture.read()[0]
            capture.release()
        try:
            if finished:
                os.replace(partial, self.folder / "preview.mp4")
                return True
            partial.unlink(missing_ok=True)
        except OSError:  # a read-only disk: a hidden partial is what no command reads
            pass
        return False

    def _drop_half_frame(self) -> None:
        """Remove the files of a frame whose `add` was cut short (by an interruption or a failed write) and any part
        of its trajectory line, so that the folder holds whole frames only."""
        if self._adding is not None:  # `add` stopped before the frame's trajectory line was complete
            for path in self._frame_paths(self._adding):
                path.unlink(missing_ok=True)
                path.with_name(path.name + ".tmp").unlink(missing_ok=True)
            self._adding = None
        traj = self.folder / "trajectory.txt"
        with contextlib.suppress(FileNotFoundError):
            if traj.stat().st_size > self._traj_bytes:  # a write of its line that the disk cut short
                os.truncate(traj, self._traj_bytes)

    def _release(self) -> None:
        """Close the open trajectory file and preview video (idempotent)."""
        if not self._traj.closed:
            # a line that could not be flushed failed its `add` already (its frame is not counted): closing must not
            # raise that again and leave the run neither given up nor kept
            with contextlib.suppress(OSError):
                self._traj.close()
        if self._video is not None:
            self._video.release()
            self._video = None

    def _finish(self, interrupted: bool, extra: dict) -> dict:
        """Write the closing files into the staging folder; returns the meta dict (meta.json, written last)."""
        had_video = self._video is not None
        self._release()
        self._drop_half_frame()
        if had_video:
            os.replace(self.folder / _PREVIEW_PARTIAL, self.folder / "preview.mp4")
        if self.frames == 0:
            raise _RefusedClose(f"{self.out}: no frame was written")
        k_text = io.StringIO()
        np.savetxt(k_text, self.K)
        _replace_bytes(self.folder / "K.txt", k_text.getvalue().encode(), fsync=True)
        if self.fusion is None:
            if self._n_pts > self.max_points:
                self._thin()
            pts = np.concatenate(self._pts) if self._pts else np.empty((0, 3), np.float32)  # every frame failed
            cols = np.concatenate(self._cols) if self._cols else np.empty((0, 3), np.uint8)
            write_ply(self.folder / "points.ply", pts, cols)
        else:
            xyz, rgb, dropped = self.fusion.result()
            write_ply(self.folder / "points.ply", xyz, rgb)
            self._n_pts = len(xyz)
            logger.info(
                "%s: %d fused voxels of %g; left out %d seen in < %d frames, %d with < %d occupied neighbours",
                self.out / "points.ply", len(xyz), self.fusion.voxel, dropped, self.fusion.min_views,
                self.fusion.dropped_isolated, self.fusion.min_neighbors,
            )  # fmt: skip
        if self._n_pts == 0 and self.frames > len(self.pose_failed):
            # an empty cloud reads as a broken run in a viewer or an export: say which setting left it empty
            logger.warning(
                "%s: no point is above conf_thresh=%g in any frame%s, so points.ply is empty (the depth maps and "
                "cameras are written); a lower conf_thresh keeps more points",
                self.out / "points.ply", self.conf_thresh,
                "" if self.fusion is None else " or kept by the voxel filters (min_views, min_neighbors)",
            )  # fmt: skip
        if self.pose_failed:
            logger.warning(
                "%s: the camera fit failed for %d of %d frames (meta.json pose_failed_frames); exports leave them out",
                self.out, len(self.pose_failed), self.frames,
            )  # fmt: skip
        meta = {
            "frames": self.frames,
            "image_size_hw": list(self.image_size_hw),
            # no frame had a depth: every PNG is 0, and the scale is that of a 1-unit range top
            "depth_png_scale": self.scale if self.scale is not None else _PNG_MAX / max(self.png_headroom, 1e-6),
            "depth_png_note": "depth = png / depth_png_scale (in `units`), 0 = no depth (invalid, not positive or "
            "deeper than the range); the npy files hold exact values (NaN = no depth)",
            "conf_thresh_ply": self.conf_thresh,
            "ply_points": self._n_pts,
            "fov_inside_fraction": None if self._fov_mask is None else float(self._fov_mask.mean()),
            "preview": "preview.mp4 (input | depth, turbo: near red, far blue)" if self.preview else None,
            "preview_depth_range": list(self._range) if self._range else None,
            "preview_codec": self.preview_codec,
            "fps": self.fps,
            "units": self.units,
            "trajectory_note": "trajectory.txt timestamp = frame index / fps; frames in pose_failed_frames carry the "
            "previous frame's T_wc (drop them before scoring a trajectory)",
            "pose_failed_frames": self.pose_failed,
            "depth_png_overflow_px": self.depth_png_overflow_px,
            "depth_png_nonpositive_px": self.depth_png_nonpositive_px,
            "images": "images/{index:06d}.png (RGB input at image_size_hw, K's resolution)" if self.images else None,
        }
        if self.fusion is not None:  # only here, so that a plain run's meta.json stays what it was
            meta["ply_note"] = "one point per occupied voxel: confidence-weighted mean of its points and colours"
            meta["ply_voxel"] = self.fusion.voxel
            meta["ply_voxel_requested"] = self.fusion.requested_voxel
            meta["ply_voxel_coarsened"] = self.fusion.coarsened
            meta["ply_min_views"] = self.fusion.min_views
            meta["ply_voxels_below_min_views"] = dropped
            meta["ply_min_neighbors"] = self.fusion.min_neighbors
            meta["ply_voxels_isolated"] = self.fusion.dropped_isolated
            meta["ply_points_beyond_grid"] = self.fusion.dropped_far
        if self._fov_mask is not None and not self._fov_mask.all():  # exports hand it to splatting / COLMAP
            mask_png = self.folder / "fov_mask.png"
            _replace_bytes(mask_png, _png_bytes(self._fov_mask.astype(np.uint8) * 255, mask_png), fsync=True)
            meta["fov_mask"] = "fov_mask.png (255 = inside the field of view, 0 = the surround; the last frame's)"
        if interrupted:  # only then, so that a plain run's meta.json stays what it was
            meta["interrupted"] = True
        clash = sorted(set(extra) & set(meta))
        if clash:
            raise _RefusedClose(f"ResultWriter.close(extra=...): {clash} are the writer's own meta.json entries")
        meta.update(extra)
        _replace_bytes(self.folder / "meta.json", json.dumps(meta, indent=2).encode(), fsync=True)
        return meta


def save_results(
    results: Iterable[FrameResult],
    out: str | Path,
    conf_thresh: float = 1.5,
    ply_stride: int = 2,
    fps: float = 1.0,
    images: bool = True,
    voxel: float | None = None,
    metric: bool = False,
    own: tuple[str, ...] = (),
    finish: Callable[[Path], None] | None = None,
) -> dict:
    """Write results (a list, or `Reconstructor.stream(...)` for bounded memory) with a `ResultWriter`: depth maps,
    trajectory.txt (TUM, camera-to-world), K.txt, points.ply, meta.json and (with `images`) the input frames under
    `out`; with `voxel`, points.ply is voxel-fused (see `ResultWriter`); `metric` (the model is known to be metric)
    makes meta.json `units` "mm". Returns the meta dict.

    `finish(folder)`, when given, runs after the last frame with the writer's staging folder, to write the caller's
    own files (named in `own`, as `ResultWriter` takes it) into the run: they are swapped in with it, and if
    `finish` fails the run is given up, `out` keeping what it held. A failed write of `out` at a frame (a full disk)
    keeps the frames before it, unfinished, beside `out`; any other error at a frame gives the run up too
    (`ResultWriter.give_up`)."""
    writer = ResultWriter(
        out,
        conf_thresh=conf_thresh,
        ply_stride=ply_stride,
        fps=fps,
        images=images,
        voxel=voxel,
        metric=metric,
        own=own,
    )
    try:
        for r in results:
            writer.add(r)
    except BaseException as err:
        # a full disk at a frame keeps the frames so far, else `out` keeps what it held; give_up sets the cause
        raise writer.give_up(err)  # noqa: B904
    try:
        if finish is not None:
            finish(writer.folder)
    except BaseException:
        writer.abort()
        raise
    return writer.close()
