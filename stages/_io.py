"""Helpers shared by the stage modules: the per-unit HDF5 file of an upstream stage, its arrays, the progress
bars a stage draws inside a unit (`frame_bar`) and the weights a learned backend is configured with."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endo3r.backends import require_weights_file
from endo3r.backends.h5io import FramesH5
from pipeline import UpstreamUnit
from pipeline.progress import Bar, progress_bar


def upstream_h5(up: UpstreamUnit, stage: str) -> FramesH5:
    """The `<stage>.h5` file an upstream unit wrote (every stage writes exactly one, named after itself)."""
    path = up.files.get(f"{stage}.h5")
    if path is None:
        raise ValueError(f"upstream unit {up.dir} has no {stage}.h5 (files: {sorted(up.files)})")
    return FramesH5(Path(path))


def weights_path(stage: str, key: str, value: str, what: str, source: str, directory: bool = False) -> Path:
    """The weights file (`directory`: model folder) a stage's learned backend is configured with, for its
    `hashed_files`: they enter the cache key, so planning needs them before any unit runs.

    Raises:
        WeightsNotFoundError: naming the prepare override to set (`stages.<stage>.params.<key>`), where the
            weights come from (`source`) and the other way out (another backend).
    """
    where = f"{source}; or choose another stages.{stage}.params.backend"
    return require_weights_file(value or "<unset>", f"{what} (stages.{stage}.params.{key})", where, directory=directory)


def attr_array(h5: FramesH5, name: str) -> np.ndarray | None:
    """A matrix stored as a file attribute (K, R1), or None when the dataset does not have it."""
    value = h5.attrs.get(name)
    return None if value is None else np.asarray(value, dtype=np.float64)


def frame_bar(iterable=None, *, total: int | None, desc: str, progress: bool, unit: str = "frame") -> Bar:
    """The progress bar of a loop inside a unit (over frames or chunks), below the engine's unit bar.

    Always with a total, so a pass reads `k/n` rather than `0chunk`. On a terminal it takes the next free line and
    is cleared when done; into a log (stderr not a tty) it writes plain lines and ends with one at `k/n`, so the log
    shows that the pass ran to `n/n` (`pipeline.progress`).

    Args:
        iterable: what to iterate, or None for a manual bar (`update`).
        total: steps of the loop (frames or chunks).
        desc: the bar's label, e.g. `rectify sequence_0000`.
        progress: show it (`UnitContext.progress`, the prepare's `progress`).
        unit: what one step is.
    """
    return progress_bar(iterable, total=total, desc=desc, unit=unit, leave=False, disable=not progress)


def imap_frames(fn, items, threads: int, make_state, desc: str, progress: bool, lookahead: int | None = None):
    """`fn(state, item)` for each item, yielded in input order, over a thread pool with one `make_state()` (a
    backend) per thread.

    OpenCV's matchers release the GIL but keep per-call state, so each thread gets its own instance. At most
    `lookahead` (default 4 x threads) results wait to be consumed, so a stage can write a long video frame by frame
    without holding it in memory. `threads <= 1` runs in the calling thread. `progress` shows the frame bar (a
    stage passes `UnitContext.progress`, the prepare's `progress`).
    """
    import threading
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    import cv2
    from threadpoolctl import threadpool_limits

    items = list(items)
    bar = frame_bar(total=len(items), desc=desc, progress=progress)
    if threads <= 1:
        state = make_state()
        try:
            for it in items:
                yield fn(state, it)
                bar.update()
        finally:
            bar.close()
        return
    local = threading.local()

    def call(it):
        if not hasattr(local, "state"):
            local.state = make_state()
        return fn(local.state, it)

    # The pool is the parallelism: BLAS / OpenCV threads inside each call would oversubscribe the cores
    # (bench/prepare.py, quiet 2-core machine: rectify+SGBM+DIS at 25.9 frames/s this way, 18-24 without).
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    window = max(lookahead or 4 * threads, threads)
    pool = ThreadPoolExecutor(max_workers=threads)
    try:
        with threadpool_limits(limits=1):
            pending, todo = deque(), iter(items)
            for it in todo:
                pending.append(pool.submit(call, it))
                if len(pending) >= window:
                    break
            while pending:
                result = pending.popleft().result()
                for it in todo:  # keep the window full: one new item per consumed result
                    pending.append(pool.submit(call, it))
                    break
                yield result
                bar.update()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        cv2.setNumThreads(previous)
        bar.close()
