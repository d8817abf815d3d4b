"""bench/_results.py's SIGTERM handler, shared by stream.py, train_step.py and gpu_checks.py: a `timeout` stops a
benchmark with `Stopped` (so it writes its JSON) even with pycolmap loaded, whose glog would abort the process."""

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"

# Run in a child process: the handler replaces the interpreter-wide SIGTERM handler, which pytest's must keep.
CHILD = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, sys.argv[1])
    from _results import Stopped, install_stop_handler, stop_signal

    assert stop_signal() is None
    previous = install_stop_handler("before the end")
    assert "pycolmap" in sys.modules, "pycolmap must be imported before the handler is set"
    import pycolmap  # imported again later (as the camera backends do): our handler must stay
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        signal.pause()  # the handler runs at the next bytecode; never reached once it raised
    except Stopped as err:
        assert not isinstance(err, OSError)  # an `except OSError` in the timed code must not swallow a stop
        print(f"caught: {err}; first signal {stop_signal()}; previous default {previous == signal.SIG_DFL}")
    """
)


def test_sigterm_raises_stopped_with_pycolmap_loaded():
    pytest.importorskip("pycolmap")
    env = {**os.environ, "PYTHONPATH": str(BENCH.parent)}
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(BENCH)], capture_output=True, text=True, timeout=60, env=env
    )
    assert done.returncode == 0, done.stderr[-2000:]
    term = int(signal.SIGTERM)
    want = f"caught: stopped by signal {term} (a time limit) before the end; first signal {term}"
    assert done.stdout.strip() == f"{want}; previous default True"


@pytest.mark.parametrize("script", ["stream.py", "train_step.py", "gpu_checks.py"])
def test_every_bench_with_a_stop_uses_the_shared_handler(script):
    source = (BENCH / script).read_text()
    assert "install_stop_handler(" in source
    assert "signal.signal(signal.SIGTERM, _" not in source and "def _stop_on_sigterm" not in source
