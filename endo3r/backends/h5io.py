"""Per-sequence HDF5 caches: one file per sequence and stage, one frame per chunk, compressed.

Writing is atomic: the file is written under a temporary name in the same folder, fsynced, renamed over the final
name with `os.replace`, and the folder is fsynced, so a reader never sees a half-written file.

Dtype policy: floating arrays are stored as float16 (depth in mm and flow in px fit its range with ~0.05 %
relative precision), optionally rounded to a quantum first (`quantum={name: q}`: values become multiples of q,
which zeroes float16's noisy low mantissa bits and roughly halves the compressed size; q = 1/64 px for flow is
far below any flow network's error). Bool and integer arrays keep their dtype.
"""

from __future__ import annotations

import errno
import logging
import numbers
import os
import resource
import shutil
from collections.abc import Mapping
from pathlib import Path

import h5py
import numpy as np

from pipeline.store import fsync_dir

log = logging.getLogger(__name__)

__all__ = ["write_frames_h5", "FramesH5", "FramesH5Writer", "FLOW_QUANTUM_PX"]

_F16_MAX = float(np.finfo(np.float16).max)

ROOM_MARGIN = 8 << 20
"""Bytes a write must leave free beyond its own (`FramesH5Writer._check_room`): HDF5's chunk cache (1 MiB per
dataset by default) and metadata go to disk when the file closes."""

FLOW_QUANTUM_PX = 1 / 32
"""Recommended `quantum` of stored flow, px. Rounding to 1/32 px adds at most 0.016 px (RMS 0.009) to DIS's
0.4-0.7 px EPE and RAFT's ~0.5 px; measured at 320x256 (bench/prepare.py, gzip 4): fwd + bwd flow with masks take
~120 KB per frame against ~156 KB at 1/64 px, which brings depth + flow + masks under the 200 KB target."""


class FramesH5Writer:
    """Frame-by-frame writer of one HDF5 file, so a long video never has to sit in memory.

    Arrays grow along their first (frame) axis, one frame per chunk. Everything goes to a temporary file beside
    `path`, which is fsynced and renamed onto `path` only when the `with` block exits without an error; on an error
    the temporary file is deleted, so `path` is either absent or complete.

    Example:
        with FramesH5Writer(out / "rectify.h5", dtypes={"T_wc": "float64"}) as w:
            for frame in frames:
                w.append("left", frame.image[None])
            w.attrs["K"] = K
    """

    def __init__(
        self,
        path: str | Path,
        *,
        float_dtype: str = "float16",
        dtypes: Mapping[str, str] | None = None,
        quantum: Mapping[str, float] | None = None,
        compression: str = "gzip",
        level: int = 4,
    ):
        """
        Args:
            path: final file path.
            float_dtype: storage dtype of floating arrays ("float16" or "float32").
            dtypes: per-name dtype overrides.
            quantum: per-name rounding step applied to floating arrays before the cast (see module docstring).
            compression: "gzip" (portable) or "lzf" (faster, h5py only).
            level: gzip level 0..9 (ignored for lzf).
        """
        if compression not in ("gzip", "lzf"):
            raise ValueError(f"write_frames_h5: compression must be 'gzip' or 'lzf', got {compression!r}")
        if float_dtype not in ("float16", "float32", "float64"):
            raise ValueError(f"write_frames_h5: float_dtype must be float16, float32 or float64, got {float_dtype!r}")
        for name, q in (quantum or {}).items():
            # q = 0 would store NaN (0/0) and a negative or NaN step is meaningless: refuse before writing anything.
            if isinstance(q, bool) or not (isinstance(q, numbers.Real) and np.isfinite(q) and q > 0):
                raise ValueError(f"write_frames_h5: quantum['{name}'] must be a finite step > 0, got {q!r}")
        self.path = Path(path)
        self.float_dtype = float_dtype
        self.dtypes = dict(dtypes or {})
        self.quantum = dict(quantum or {})
        self.opts = {"compression": compression, "shuffle": True}
        if compression == "gzip":
            self.opts["compression_opts"] = int(level)
        self.attrs: dict = {}
        """File attributes written on close (JSON-able scalars, strings, small arrays)."""
        self._tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        self._file: h5py.File | None = None

    def __enter__(self) -> FramesH5Writer:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = h5py.File(self._tmp, "w")
        return self

    def _prepare(self, name: str, arr: np.ndarray) -> np.ndarray:
        arr = np.asarray(arr)
        if arr.ndim < 1 or "/" in name:
            raise ValueError(f"write_frames_h5: '{name}' must be a (T, ...) array with a name without '/'")
        dt = np.dtype(self.dtypes.get(name, self.float_dtype if arr.dtype.kind == "f" else arr.dtype))
        if arr.dtype.kind == "f":
            if name in self.quantum:
                q = float(self.quantum[name])
                arr = np.round(arr / q) * q
            if dt == np.float16 and arr.size:
                # A masked reduction avoids copying the finite values out (a large share of the write time).
                peak = float(np.max(np.abs(arr), initial=0.0, where=np.isfinite(arr)))
                if peak > _F16_MAX:
                    raise ValueError(
                        f"write_frames_h5: '{name}' has |values| up to {peak:.3g}, "
                        f"beyond float16's {_F16_MAX}; store it as float32 via dtypes"
                    )
        return arr.astype(dt, copy=False)

    def __contains__(self, name: str) -> bool:
        return self._file is not None and name in self._file

    def append(self, name: str, frames: np.ndarray) -> None:
        """Append (n, ...) frames to array `name` (created on first use with that frame shape)."""
        if self._file is None:
            raise RuntimeError("FramesH5Writer: use it as a context manager")
        arr = self._prepare(name, frames)
        if name not in self._file:
            frame_shape = arr.shape[1:]
            if 0 in frame_shape:
                self._file.create_dataset(name, data=arr)
                return
            self._file.create_dataset(
                name,
                shape=(0, *frame_shape),
                maxshape=(None, *frame_shape),
                dtype=arr.dtype,
                chunks=(1, *frame_shape),
                **self.opts,
            )
        ds = self._file[name]
        if arr.shape[1:] != ds.shape[1:] or arr.dtype != ds.dtype:
            raise ValueError(
                f"write_frames_h5: '{name}' frames are {arr.dtype} {arr.shape[1:]}, the array holds "
                f"{ds.dtype} {ds.shape[1:]}"
            )
        n = ds.shape[0]
        if ds.chunks is None:
            # Empty frames cannot be chunked, so that dataset is not resizable: it holds no values, only a
            # count, and is recreated one size larger.
            del self._file[name]
            self._file.create_dataset(name, data=np.empty((n + arr.shape[0], *arr.shape[1:]), arr.dtype))
            return
        self._check_room(arr.nbytes)
        ds.resize(n + arr.shape[0], axis=0)
        ds[n:] = arr

    def _check_room(self, nbytes: int) -> None:
        """Raise a full-disk OSError before HDF5 writes `nbytes` (uncompressed: an upper bound) where the disk
        has not that much free plus `ROOM_MARGIN` (the chunk cache HDF5 flushes at close), or the file would pass
        the process's file-size limit (EFBIG): a write that fails there can crash the whole process when HDF5 then
        closes the file (a segfault in h5py's close)."""
        need = nbytes + ROOM_MARGIN
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]  # `ulimit -f`: a write past it fails with EFBIG
        if limit != resource.RLIM_INFINITY and os.path.getsize(self._tmp) + need > limit:
            raise OSError(
                errno.EFBIG,
                f"{self.path}: {nbytes / 1e6:.1f} MB more would pass this process's file-size limit of "
                f"{limit / 1e6:.1f} MB (`ulimit -f`; {ROOM_MARGIN >> 20} MB kept for HDF5's close)",
            )
        try:
            free = shutil.disk_usage(self._tmp.parent).free
        except OSError:
            return
        if free < need:
            raise OSError(
                errno.ENOSPC,
                f"{self.path}: no space left on device for {nbytes / 1e6:.1f} MB more ({free / 1e6:.1f} MB free, "
                f"{ROOM_MARGIN >> 20} MB of it kept for HDF5's close; checked before HDF5 writes it)",
            )

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                for k, v in self.attrs.items():
                    self._file.attrs[k] = v
            self._file.close()
            if exc_type is None:
                with open(self._tmp, "rb+") as fh:
                    os.fsync(fh.fileno())
                os.replace(self._tmp, self.path)
                fsync_dir(self.path.parent)
        finally:
            self._file = None
            if self._tmp.exists():
                self._tmp.unlink()


def write_frames_h5(
    path: str | Path,
    arrays: Mapping[str, np.ndarray],
    *,
    float_dtype: str = "float16",
    dtypes: Mapping[str, str] | None = None,
    quantum: Mapping[str, float] | None = None,
    compression: str = "gzip",
    level: int = 4,
    attrs: Mapping | None = None,
) -> Path:
    """Write whole frame-indexed arrays to one HDF5 file atomically (`FramesH5Writer` in one call).

    Args:
        path: final file path.
        arrays: name -> (T, ...) array; the first axis is the frame index (lengths may differ, e.g. flow has T-1).
        float_dtype, dtypes, quantum, compression, level: as `FramesH5Writer`.
        attrs: file attributes (JSON-able scalars / strings).

    Returns:
        The final path.
    """
    with FramesH5Writer(
        path, float_dtype=float_dtype, dtypes=dtypes, quantum=quantum, compression=compression, level=level
    ) as w:
        for name, arr in arrays.items():
            w.append(name, arr)
        w.attrs.update(attrs or {})
    return Path(path)


class FramesH5:
    """Lazy reader of a `write_frames_h5` file; safe in DataLoader workers (opens per process, on first use).

    Example:
        r = FramesH5(path); depth = r.read("depth", 3)  # (H, W) float32
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"FramesH5: '{self.path}' does not exist")
        self._file: h5py.File | None = None
        self._pid: int | None = None

    def _f(self) -> h5py.File:
        # A handle opened before a fork must not be used by the child (h5py/HDF5 are not fork-safe).
        if self._file is None or self._pid != os.getpid():
            try:
                self._file = h5py.File(self.path, "r")
            except OSError as e:  # h5py's message (e.g. "truncated file: eof = ...") does not name the file
                raise OSError(f"FramesH5: cannot open '{self.path}' as HDF5: {e}") from e
            self._pid = os.getpid()
        return self._file

    def keys(self) -> list[str]:
        """Names of the stored arrays."""
        return list(self._f().keys())

    def __contains__(self, name: str) -> bool:
        return name in self._f()

    def length(self, name: str) -> int:
        """Number of frames of array `name`."""
        return int(self._f()[name].shape[0])

    @property
    def attrs(self) -> dict:
        """File attributes."""
        return dict(self._f().attrs)

    def read(self, name: str, index: int | slice | None = None) -> np.ndarray:
        """Frames of `name` (all when index is None); float16 comes back as float32."""
        if name not in self._f():
            raise KeyError(f"FramesH5: '{self.path}' has no array '{name}' (has {self.keys()})")
        ds = self._f()[name]
        arr = ds[()] if index is None else ds[index]
        return arr.astype(np.float32) if arr.dtype == np.float16 else arr

    def close(self) -> None:
        """Close the handle (reopened on the next read)."""
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __getstate__(self):
        return {"path": self.path, "_file": None, "_pid": None}

    def __enter__(self) -> FramesH5:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
