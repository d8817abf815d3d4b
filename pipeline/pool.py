"""Unit execution in worker processes that survive their workers' deaths, and workers that die with their parent.

`run_pooled` runs a stage's units in spawn process pools. A worker that dies (segfault, OOM kill) breaks its pool,
which then fails every unfinished unit alike; only the unit that killed it fails, the others run again (see
`run_pooled`). `die_with_parent` is each worker's initializer: a SIGKILLed prepare leaves no process writing into
the cache or holding GPU memory.
"""

from __future__ import annotations

import contextlib
import ctypes
import faulthandler
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Protocol

from pipeline.units import UnitResult, UnitTask, execute_unit, write_failure

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_PARENT_POLL_S = 1.0  # how often a pool worker without prctl checks that its parent is alive


class Progress(Protocol):
    """What counts finished units (the runner's `progress_bar`: a tqdm bar or a log's lines)."""

    def update(self, n: int = 1) -> object: ...


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(_PARENT_POLL_S)
        if os.getppid() != parent_pid:  # reparented: the main process is gone
            os._exit(1)


def die_with_parent(parent_pid: int) -> None:
    """Pool initializer: end this worker when the main process dies, even by SIGKILL.

    Without it the workers of a killed prepare keep running queued units into the cache (racing a rerun) and keep
    their GPU memory, then wait forever on the dead pipe. Linux: the kernel sends SIGTERM on the parent's death
    (prctl PR_SET_PDEATHSIG). Everywhere: a daemon thread exits once the parent pid changes (covers kernels
    without prctl and a parent that died before prctl was set).
    """
    # a forked worker inherits the prepare's SIGTERM handler (pipeline.stop): it must die of SIGTERM instead
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
                log.warning("prctl(PR_SET_PDEATHSIG) failed: %s", os.strerror(ctypes.get_errno()))
        except (OSError, AttributeError) as e:
            log.warning("prctl unavailable (%s); pool workers poll for their parent instead", e)
    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="parent-watch", daemon=True).start()


def enable_faulthandler() -> None:
    """Make a native crash (segfault in OpenCV / ffmpeg / h5py, abort) print every thread's Python stack on stderr.

    The only trace such a crash leaves of which unit and which line it was in. A host that enabled it already
    (pytest, `python -X faulthandler`) keeps its own; a stderr without a file descriptor (a notebook) goes without.
    """
    if faulthandler.is_enabled():
        return
    try:
        faulthandler.enable(file=sys.stderr, all_threads=True)
    except (AttributeError, OSError, RuntimeError, ValueError):  # io.UnsupportedOperation is an OSError
        pass


_WORKER_STARTS = None
"""In a pool worker: the pipe it announces each unit on before running it (set by `_init_worker`)."""


def _thread_lock_for_progress_bars() -> None:
    """Give tqdm in this worker a thread lock instead of the multiprocessing lock it makes by default.

    tqdm makes that lock (a named semaphore, registered with the main process's resource tracker) for the first
    bar of a process, so every worker whose units drew a bar (`stages._io.frame_bar`) held one, unlinked only by
    the worker's exit finalizers. An interrupt ends the workers with SIGTERM (`_stop_pool`), whose default action
    runs none, and the tracker then warned "There appear to be N leaked semaphore objects to clean up at shutdown"
    as the prepare exited. A spawn worker's lock is its own, shared with no other process, so a thread lock guards
    exactly what it guarded. Not a SIGTERM handler that runs the finalizers: a Python handler runs only when the
    worker's main thread gets back to Python code, which a unit in native code (or a signal taken by another of
    its threads) delays until `_STOP_WAIT_S` has passed and the worker is SIGKILLed, and the warning comes back.
    A semaphore a unit makes itself (its own multiprocessing queue or lock) is still left to the tracker, which
    unlinks it with that warning.
    """
    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())


def _init_worker(parent_pid: int, starts) -> None:
    """Pool initializer: die with the main process (`die_with_parent`), keep the units' progress bars from making
    a semaphore the interrupt would leak (`_thread_lock_for_progress_bars`), print the Python stack on a native
    crash (`enable_faulthandler`) and keep the pipe units are announced on."""
    global _WORKER_STARTS
    die_with_parent(parent_pid)
    _thread_lock_for_progress_bars()
    enable_faulthandler()
    _WORKER_STARTS = starts


def _execute_announced(task: UnitTask) -> UnitResult:
    """`execute_unit` in a pool worker, after telling the main process which worker took the unit: when a worker
    dies (segfault, OOM kill) the pool fails every unfinished future alike, and only this tells the units that were
    running from those still queued."""
    if _WORKER_STARTS is not None:
        _WORKER_STARTS.send((task.unit, os.getpid()))
    return execute_unit(task)


def _exit_text(code: int | None) -> str:
    """`killed by signal SIGKILL` / `exit code 3` / `exit code unknown` for a worker's `Process.exitcode`."""
    if code is None:
        return "exit code unknown"
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


@dataclass
class _PoolRound:
    """What one process pool did before it ended (normally or broken by a dead worker)."""

    results: list[UnitResult]
    """Units that came back (succeeded or failed in the unit's own code)."""
    unfinished: list[UnitTask]
    """Units whose futures the broken pool failed, in submission order (running ones and queued ones alike)."""
    started: dict[str, int]
    """Unit -> pid of the worker that took it (announced before running it)."""
    exit_codes: dict[int, int | None]
    """Worker pid -> its exit code (negative: the signal), where the pool lets it be read."""

    @property
    def broken(self) -> bool:
        """Whether a worker died and the pool failed the unfinished units."""
        return bool(self.unfinished)

    def running(self) -> list[UnitTask]:
        """The unfinished units a worker had taken when the pool broke."""
        return [t for t in self.unfinished if t.unit in self.started]


def _submit_and_collect(
    pool: ProcessPoolExecutor,
    tasks: list[UnitTask],
    bar: Progress,
    results: list[UnitResult],
    unfinished: list[UnitTask],
) -> dict:
    """Submit `tasks` to `pool` and collect them into `results` (came back) and `unfinished` (failed by a broken
    pool); returns the pool's worker processes (pid -> process) once it broke, for their exit codes, else {}."""
    procs: dict = {}
    futures = {}
    for t in tasks:
        try:
            futures[pool.submit(_execute_announced, t)] = t
        except BrokenProcessPool:  # a worker died while units were still being handed over
            procs = dict(getattr(pool, "_processes", None) or {})
            unfinished.append(t)
    for fut in as_completed(futures):
        t = futures[fut]
        if fut.cancelled():  # not started after another unit found the disk full (below)
            continue
        try:
            res = fut.result()
        except BrokenProcessPool:
            if not procs:
                # The pool's workers, for their exit codes once it has joined them (a private attribute, hence the
                # fallback: the codes are then unknown, the units still retried).
                procs = dict(getattr(pool, "_processes", None) or {})
            unfinished.append(t)
            continue
        except Exception as e:  # noqa: BLE001 - e.g. the task could not be pickled
            res = UnitResult(unit=t.unit, record=None, error=f"{type(e).__name__}: {e}")
            write_failure(t.partial, t.unit, res.error, "")
        results.append(res)
        bar.update(1)
        if res.disk_full:  # every queued unit would fail alike, each after its own work
            dropped = sum(f.cancel() for f in futures if not f.done())
            if dropped:
                log.error("unit %s: the disk is full; %d queued unit(s) are not run", t.unit, dropped)
    return procs


_STOP_WAIT_S = 5.0
"""How long an interrupted pool's workers get to die of SIGTERM before they are SIGKILLed."""


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """End an interrupted pool at once: drop the queued units, SIGTERM the workers (they die of it, see
    `die_with_parent`), reap them (SIGKILL after `_STOP_WAIT_S`), and do not wait for the pool's own shutdown."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(OSError, ValueError):  # exited already
            p.terminate()
    deadline = time.monotonic() + _STOP_WAIT_S
    for p in procs:
        with contextlib.suppress(OSError, ValueError):
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join(1.0)


def _pool_round(tasks: list[UnitTask], workers: int, bar: Progress) -> _PoolRound:
    """Run `tasks` in one fresh spawn pool of `workers` processes until all came back or the pool broke."""
    # spawn: workers start clean (no forked torch / CUDA / thread state); they get this process's sys.path.
    ctx = multiprocessing.get_context("spawn")
    # A bare pipe, no lock: a worker killed while holding a queue's lock would block every later writer. Each
    # announcement is one write of far less than PIPE_BUF bytes, which POSIX makes atomic between writers.
    reader_end, starts = ctx.Pipe(duplex=False)
    started: dict[str, int] = {}

    def drain() -> None:
        # Read while the pool runs: a pipe nobody reads fills up (64 KiB) and would block the workers' announcements.
        while (item := reader_end.recv()) is not None:
            started[item[0]] = item[1]

    reader = threading.Thread(target=drain, name="unit-starts", daemon=True)
    reader.start()
    results: list[UnitResult] = []
    unfinished: list[UnitTask] = []
    procs: dict = {}
    try:
        pool = ProcessPoolExecutor(
            max_workers=min(workers, len(tasks)),
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(os.getpid(), starts),
        )
        try:
            procs = _submit_and_collect(pool, tasks, bar, results, unfinished)
        except BaseException:
            # Ctrl-C / SIGTERM (`stop.Terminated`): leaving a `with` block would wait for every running and queued
            # unit. Their claims die with the workers, and an unfinished unit has no record (nothing of it is under
            # a final name), so stopping them now loses only their work so far.
            _stop_pool(pool)
            raise
        pool.shutdown(wait=True)
    finally:
        starts.send(None)  # every worker has exited: nothing else writes now
        reader.join()
        starts.close()
        reader_end.close()
    order = {t.unit: i for i, t in enumerate(tasks)}
    unfinished.sort(key=lambda t: order[t.unit])
    codes = {pid: getattr(p, "exitcode", None) for pid, p in procs.items()}
    return _PoolRound(results=results, unfinished=unfinished, started=started, exit_codes=codes)


def _died(task: UnitTask, why: str) -> UnitResult:
    """The result (and `failed/<unit>.json`) of a unit whose worker process died."""
    error = f"worker process died ({why})"
    if task.partial.is_dir():
        write_failure(task.partial, task.unit, error, "")
    return UnitResult(unit=task.unit, record=None, error=error)


def run_pooled(tasks: list[UnitTask], workers: int, bar: Progress) -> list[UnitResult]:
    """Run units in process pools, surviving workers that die (segfault, OOM kill).

    A dead worker breaks its pool, which then fails every unfinished unit alike. Only the unit that killed it may
    fail: the units running when it broke become suspects and rerun later one at a time (a pool of one worker), the
    ones still queued go on in a new pool. In a pool of one worker the unit it had taken is the culprit: it fails
    with the dead worker's signal or exit code; the others just ran late. A worker that dies while no unit is
    running (an idle worker the OOM killer chose) costs the units a new parallel pool, not their parallelism; only a
    second such break in a row sends them to run one at a time. A unit that finished just before a break finds its
    own record when resubmitted (`units.FOUND`), so nothing is run twice.

    Bounded: a broken parallel pool moves at least one unit to the suspects (or is one of at most two idle breaks
    in a row) and a broken single-worker pool fails at least one, so a crash that repeats every time ends after at
    most 3 x len(tasks) pools.
    """
    results: list[UnitResult] = []
    queued, suspects = list(tasks), []
    idle_breaks = 0
    while queued or suspects:
        from_queue = bool(queued)
        batch = queued if from_queue else suspects
        n = min(workers, len(batch)) if from_queue else 1
        rnd = _pool_round(batch, n, bar)
        results += rnd.results
        if from_queue:
            queued = []
        else:
            suspects = []
        if not rnd.broken:
            continue
        running = rnd.running()
        if n > 1:
            if running:
                idle_breaks = 0
                ran = {t.unit for t in running}
                queued = [t for t in rnd.unfinished if t.unit not in ran]
                suspects += running
                log.warning(
                    "a worker process died; unit(s) %s were running: each reruns alone later, %d queued unit(s) go on "
                    "in a new pool",
                    ", ".join(t.unit for t in running),
                    len(queued),
                )
            elif idle_breaks == 0:
                idle_breaks = 1
                queued = rnd.unfinished
                log.warning("a worker process died while no unit was running; %d unit(s) go on in a new pool",
                            len(queued))  # fmt: skip
            else:
                idle_breaks = 0
                suspects += rnd.unfinished
                log.warning("a worker process died again while no unit was running; %d unit(s) run one at a time",
                            len(rnd.unfinished))  # fmt: skip
            continue
        if not rnd.started:  # no worker ever took a unit: the pool cannot start one, retrying cannot help
            why = "before running any unit (the pool's worker could not start)"
            for t in rnd.unfinished:
                results.append(_died(t, why))
                bar.update(1)
            continue
        # One worker runs one unit at a time: the unfinished unit it had taken broke it (the first one in
        # submission order when its announcement was lost with the worker).
        culprit = running[0] if running else rnd.unfinished[0]
        pid = rnd.started.get(culprit.unit)
        why = _exit_text(rnd.exit_codes.get(pid) if pid is not None else None) + " while running this unit alone"
        log.error("unit %s: worker process died (%s)", culprit.unit, why)
        results.append(_died(culprit, why))
        bar.update(1)
        suspects += [t for t in rnd.unfinished if t.unit != culprit.unit]
    return results
