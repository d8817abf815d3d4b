"""`generate_synthetic` on a root another process is rendering into: it waits for the render lock, re-checks, and
renders (and replaces) nothing that process rendered, so both fingerprint the same files."""

from __future__ import annotations

import fcntl
import os
import threading

import stages
from endo3r.data.synthetic import RENDER_LOCK
from stages import GenerateConfig, generate_synthetic, sequence_path

GEN = GenerateConfig(sequences=2, frames=2, width=32, height=24)


def _states(root):
    return {p.name: (os.stat(p).st_mtime_ns, os.stat(p).st_ino) for p in sorted(root.glob("sequence_*.npz"))}


def test_a_waiting_prepare_renders_nothing_the_lock_holder_rendered(tmp_path, monkeypatch):
    root = tmp_path / "raw"
    root.mkdir()
    real = stages.render_sequence
    calls = []
    monkeypatch.setattr(stages, "render_sequence", lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    done = []
    fd = os.open(root / RENDER_LOCK, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # "the other shard", rendering every seed while it holds the lock
        t = threading.Thread(target=lambda: done.append(generate_synthetic(root, GEN, progress=False)))
        t.start()
        t.join(0.5)
        assert t.is_alive() and not calls  # waiting, not rendering
        for seed in range(GEN.sequences):
            real(root, seed, GEN, progress=False)
        rendered = _states(root)
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
    t.join(60)
    assert done == [[sequence_path(root, s) for s in range(GEN.sequences)]]
    assert calls == [] and _states(root) == rendered  # nothing rendered twice, nothing replaced


def test_a_rendered_root_is_only_read(tmp_path):
    root = tmp_path / "raw"
    generate_synthetic(root, GEN, progress=False)
    (root / RENDER_LOCK).unlink()
    before = _states(root)
    generate_synthetic(root, GEN, progress=False)
    assert not (root / RENDER_LOCK).exists() and _states(root) == before
