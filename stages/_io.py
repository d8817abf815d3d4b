"""Helpers shared by the stage modules: the per-unit HDF5 file of an upstream stage, and its arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endo3r.backends.h5io import FramesH5
from pipeline import UpstreamUnit


def upstream_h5(up: UpstreamUnit, stage: str) -> FramesH5:
    """The `<stage>.h5` file an upstream unit wrote (every stage writes exactly one, named after itself)."""
    path = up.files.get(f"{stage}.h5")
    if path is None:
        raise ValueError(f"upstream unit {up.dir} has no {stage}.h5 (files: {sorted(up.files)})")
    return FramesH5(Path(path))


def attr_array(h5: FramesH5, name: str) -> np.ndarray | None:
    """A matrix stored as a file attribute (K, R1), or None when the dataset does not have it."""
    value = h5.attrs.get(name)
    return None if value is None else np.asarray(value, dtype=np.float64)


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
    from tqdm import tqdm

    items = list(items)
    bar = tqdm(total=len(items), desc=desc, unit="frame", leave=False, disable=not progress)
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
