"""Bounded memory of the data-prep stages: the frames a stage holds at once must not depend on the video's length.

README: "every stage reads and writes frame by frame (or in `runtime.batch_size` chunks)". RSS is too noisy and
too slow for the default suite (bench/prepare_memory.py measures it), so these tests count instead: every array
a stage gets (raw frames from a generated fake sequence, `FramesH5.read` results) and every array it writes
(`FramesH5Writer.append`) is tracked by weak reference, weighted by its frames, and at each read, write and shard
sample the frames still referenced are summed. A stage that keeps a list of frames, reads a whole dataset or
buffers its outputs holds more frames on a longer video; a streaming one holds the same number at any length.
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from endo3r.backends.h5io import FramesH5, FramesH5Writer
from endo3r.backends.stereo_depth import SGBMParams
from endo3r.data.schema import Frame, Sequence
from pipeline import UnitContext, UpstreamUnit
from stages import optical_flow, pack, rectify, stereo_depth, video_depth

LOG = logging.getLogger(__name__)
W, H = 128, 96
SHORT, LONG = 12, 36


def _root(a: np.ndarray) -> np.ndarray:
    """The array that owns `a`'s memory (a view keeps it alive, so the owner is what to watch)."""
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


class HeldFrames:
    """Frames of tracked arrays that are still referenced somewhere; `peak` is the most seen at any check."""

    def __init__(self) -> None:
        self._refs: list[tuple[weakref.ref, int]] = []
        self.peak = 0

    def track(self, a, frames: int) -> None:
        if isinstance(a, np.ndarray) and a.size:
            self._refs.append((weakref.ref(_root(a)), frames))

    def reset(self) -> None:
        self._refs, self.peak = [], 0

    def check(self) -> None:
        self._refs = [(r, n) for r, n in self._refs if r() is not None]
        self.peak = max(self.peak, sum(n for _, n in self._refs))


@dataclass
class GeneratedSequence(Sequence):
    """A rectified stereo video made frame by frame as it is iterated (nothing is kept): a textured plane at
    `depth_mm` moving sideways, so SGBM and DIS have something to match."""

    n: int = 0
    """Frames."""
    held: HeldFrames | None = None
    """Where the yielded frames' arrays are tracked."""

    def __len__(self) -> int:
        return self.n

    def _iter_frames(self):
        f, depth_mm = 100.0, 50.0
        K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
        disparity = int(round(f * self.baseline_mm / depth_mm))
        texture = np.random.default_rng(0).integers(0, 256, (H, W + disparity + 2 * self.n, 3), dtype=np.uint8)
        for i in range(self.n):
            x0 = disparity + 2 * i
            frame = Frame(
                index=i,
                image=texture[:, x0 : x0 + W].copy(),
                image_right=texture[:, x0 - disparity : x0 - disparity + W].copy(),
                K=K,
                depth_gt=np.full((H, W), depth_mm, np.float32),
                T_wc=np.eye(4),
                timestamp=i / 30.0,
            )
            frame.T_wc[0, 3] = 0.1 * i
            for a in (frame.image, frame.image_right, frame.depth_gt):
                self.held.track(a, 1)
            self.held.check()
            yield frame


@pytest.fixture
def held(monkeypatch) -> HeldFrames:
    """Tracks every `FramesH5.read` result and every `FramesH5Writer.append` argument (both checked at each call)."""
    tracker = HeldFrames()
    read, append = FramesH5.read, FramesH5Writer.append

    def tracked_read(self, name, index=None):
        out = read(self, name, index)
        tracker.track(out, 1 if isinstance(index, int | np.integer) else len(out))
        tracker.check()
        return out

    def tracked_append(self, name, frames):
        tracker.track(frames, len(frames))
        tracker.check()
        return append(self, name, frames)

    monkeypatch.setattr(FramesH5, "read", tracked_read)
    monkeypatch.setattr(FramesH5Writer, "append", tracked_append)
    return tracker


def _upstream(out_dir: Path, info: dict) -> UpstreamUnit:
    return UpstreamUnit(out_dir, {p.name: p for p in out_dir.iterdir() if p.is_file()}, info)


def _run(module, params, runtime, out: Path, inputs: dict) -> UpstreamUnit:
    out.mkdir(parents=True)
    info = module.run_unit(UnitContext("test", "seq", params, runtime, out, inputs, LOG))
    return _upstream(out, info)


def _chain(tmp: Path, n: int, held: HeldFrames, upto: str) -> dict[str, int]:
    """Run rectify .. `upto` on an `n`-frame video; the tracker is reset before each stage, so every stage's peak
    is its own. Returns {stage: its peak held frames}."""
    peaks: dict[str, int] = {}
    seq = GeneratedSequence(dataset="test", id="seq", root=tmp, rectified=True, baseline_mm=4.0, n=n, held=held)
    ups: dict = {"raw": seq}

    def stage(name, module, params, runtime, inputs):
        held.reset()
        ups[name] = _run(module, params, runtime, tmp / name, {k: ups[k] for k in inputs})
        peaks[name] = held.peak

    stage("rectify", rectify, rectify.Params(width=W, height=H), None, ["raw"])
    if upto == "rectify":
        return peaks
    # One thread: what the pool has in flight at a check then depends on nothing but the code.
    sgbm = SGBMParams(num_disparities=16, block_size=5)
    stage("stereo_depth", stereo_depth, stereo_depth.Params(sgbm=sgbm), stereo_depth.Runtime(threads=1), ["rectify"])
    stage("optical_flow", optical_flow, optical_flow.Params(), optical_flow.Runtime(threads=1), ["rectify"])
    stage(
        "video_depth",
        video_depth,
        video_depth.Params(backend="stereo"),
        video_depth.Runtime(batch_size=3),
        ["rectify", "stereo_depth"],
    )
    if upto == "video_depth":
        return peaks
    stage(
        "pack",
        pack,
        pack.Params(clip_len=4, samples_per_shard=2),
        None,
        ["rectify", "optical_flow", "video_depth", "stereo_depth"],
    )
    return peaks


def test_generated_sequence_and_tracker_see_a_kept_list_of_frames(tmp_path):
    """The counting itself: a consumer that keeps every frame holds all of them, one that drops them holds two."""
    held = HeldFrames()
    seq = GeneratedSequence(dataset="test", id="seq", root=tmp_path, rectified=True, baseline_mm=4.0, n=5, held=held)
    kept = list(seq.frames())
    held.check()
    assert held.peak == 3 * 5  # left, right and depth of every frame
    del kept
    held = HeldFrames()
    seq.held = held
    for _ in seq.frames():
        pass
    # the frame being made and the previous one (still bound to the loop variable and the generator's local)
    assert held.peak == 3 * 2


def test_rectify_holds_the_same_frames_at_any_length(tmp_path, held):
    short = _chain(tmp_path / "short", SHORT, held, "rectify")["rectify"]
    long = _chain(tmp_path / "long", LONG, held, "rectify")["rectify"]
    out = FramesH5(tmp_path / "long" / "rectify" / "rectify.h5")
    assert out.length("left") == LONG and out.length("depth_gt") == LONG
    assert long == short, f"rectify held {short} frames on a {SHORT}-frame video, {long} on a {LONG}-frame one"


@pytest.mark.parametrize("stage", ["stereo_depth", "optical_flow", "video_depth", "pack"])
def test_downstream_stage_holds_the_same_frames_at_any_length(tmp_path, held, stage):
    upto = "pack" if stage == "pack" else "video_depth"
    short = _chain(tmp_path / "short", SHORT, held, upto)[stage]
    long = _chain(tmp_path / "long", LONG, held, upto)[stage]
    assert long == short, f"{stage} held {short} frames on a {SHORT}-frame video, {long} on a {LONG}-frame one"


def test_pack_writes_each_clip_before_reading_the_next(tmp_path, held, monkeypatch):
    """A shard buffer of encoded samples holds no arrays, so it is caught by order instead: every clip's members
    must go into the tar file (`tarfile.TarFile.addfile`, what webdataset's TarWriter writes through) before the
    next clip's frames are read."""
    import tarfile

    events: list[str] = []
    read, addfile = FramesH5.read, tarfile.TarFile.addfile

    def logged_read(self, name, index=None):
        if name == "left" and not isinstance(index, int):
            events.append("read")
        return read(self, name, index)

    def logged_addfile(self, *args, **kwargs):
        if events and events[-1] != "write":  # one event per sample, not per member
            events.append("write")
        return addfile(self, *args, **kwargs)

    _chain(tmp_path, SHORT, held, "video_depth")
    monkeypatch.setattr(FramesH5, "read", logged_read)
    monkeypatch.setattr(tarfile.TarFile, "addfile", logged_addfile)
    ups = {
        name: _upstream(tmp_path / name, {"backend": "stereo"} if name == "video_depth" else {})
        for name in ("rectify", "optical_flow", "video_depth", "stereo_depth")
    }
    _run(pack, pack.Params(clip_len=4, samples_per_shard=2), None, tmp_path / "pack", ups)
    clips = len(pack.clip_starts(SHORT, pack.Params(clip_len=4)))
    assert clips == 3
    assert events == ["read", "write"] * clips
