"""A folder image whose PNG header (IHDR) lies about its size. One whose checksum no longer matches (its width
patched) used to pass the pre-model scan, Pillow refusing the header and the scan taking that as "unknown, look at
its frame", so every frame before it was reconstructed before the run failed there: the scan now decodes a file
whose header Pillow cannot parse. One that states the first frame's size over another's pixels with a valid checksum
can only be found by decoding, which the scan does not do: its frame fails the run naming the file, exit 2, and out=
is left as it was."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import torch

import endo3r.reconstruct as reconstruct
from endo3r.frames import open_frames

ARGS = ["random_init=true", "model=tiny", "policy=spann3r", "flow=null", "preview=false", "fov=false"]
ARGS += ["pnp={backend: opencv, max_points: 200, ransac_iters: 20}"]


def _folder(path, n=5, odd_w=80):
    path.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        small = rng.integers(0, 255, (8, 10, 3), dtype=np.uint8)
        w = odd_w if i == 3 else 80
        cv2.imwrite(str(path / f"{i}.png"), cv2.resize(small, (w, 64), interpolation=cv2.INTER_CUBIC))
    return path


def _patch_width(png, width, checksum):
    """Write `width` into the file's IHDR; with `checksum`, the chunk's CRC to match (a header that lies well)."""
    data = bytearray(png.read_bytes())
    assert data[12:16] == b"IHDR"
    data[16:20] = struct.pack(">I", width)
    if checksum:
        data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    png.write_bytes(bytes(data))


def _last_line(capsys):
    return capsys.readouterr().err.strip().splitlines()[-1]


def test_a_patched_width_is_refused_before_the_model_loads(tmp_path, capsys):
    frames = _folder(tmp_path / "frames")
    _patch_width(frames / "3.png", 100, checksum=False)
    out = tmp_path / "out"
    assert reconstruct.cli([f"input={frames}", f"out={out}", f"ckpt={tmp_path / 'none.pth'}"]) == 2
    assert _last_line(capsys) == (
        f"endo3r.reconstruct: error: {frames / '3.png'} (frame 3): not a readable image (corrupt, truncated or "
        f"another format); copy it again, or move it out of the folder {frames}"
    )  # the input, not the missing checkpoint: the scan found it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]


def test_a_header_only_pillow_refuses_is_read(tmp_path):
    frames = _folder(tmp_path / "frames")
    data = (frames / "3.png").read_bytes()
    text = b"Comment\x00hello"  # an ancillary chunk with a wrong CRC: libpng warns and skips it, Pillow gives up
    chunk = struct.pack(">I", len(text)) + b"tEXt" + text + struct.pack(">I", 12345)
    (frames / "3.png").write_bytes(data[:33] + chunk + data[33:])
    assert open_frames(frames).open_error() is None
    assert [f.shape for f in open_frames(frames)] == [(64, 80, 3)] * 5


def test_a_header_stating_the_first_size_over_other_pixels_fails_at_its_frame(tmp_path, capsys):
    torch.set_num_threads(1)
    frames = _folder(tmp_path / "frames", odd_w=100)
    _patch_width(frames / "3.png", 80, checksum=True)
    assert open_frames(frames).open_error() is None  # the scan decodes nothing it can parse
    out = tmp_path / "out"
    assert reconstruct.cli([f"input={frames}", f"out={out}", *ARGS]) == 2
    assert _last_line(capsys) == (
        f"endo3r.reconstruct: error: {frames / '3.png'} (frame 3): not a readable image (corrupt, truncated or "
        "another format)"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]  # frames 0-2's staging folder is removed
