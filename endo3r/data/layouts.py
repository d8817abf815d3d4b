"""Write a `SyntheticClip` as one sequence in a real dataset's on-disk layout (as its public loaders read it).

`write_layout(clip, layout, out_dir)` for layout in `LAYOUTS`:

- ``scared``: ``dataset_N/keyframe_M/`` with ``endoscope_calibration.yaml`` (OpenCV FileStorage K1 K2 D1 D2 R T),
  keyframe ``Left_Image.png`` / ``Right_Image.png`` / ``left_depth_map.tiff`` (NaN = unknown), and
  ``data/rgb.mp4`` (left stacked over right), ``data/frame_data`` (``frame_dataXXXXXX.json``: ``camera-pose`` =
  world->camera relative to the keyframe = frame 0, mm; ``camera-calibration`` KL KR DL DR R T) and
  ``data/scene_points`` (``scene_pointsXXXXXX.tiff``: float32 XYZ of the left camera, mm, left stacked over right,
  right half zero, zeros = unknown). By default the two per-frame folders are written as ``.tar.gz`` archives,
  as the dataset is downloaded; ``archives=False`` writes them untarred.
- ``hamlyn``: ``rectifiedNN/image01/*.jpg``, ``image02/*.jpg``, ``depth01/*.png`` (uint16 mm), ``intrinsics.txt``
  (3x3), ``extrinsics.txt`` (3x4 [R|T] left->right, mm; our choice, the real file's meaning is unconfirmed).
  Needs an already-rectified rig (identity R, zero distortion, equal K, baseline along x).
- ``c3vd``: ``<seq>/{i}_color.png``, ``{i:04d}_depth.tiff`` (uint16, 100/65535 mm per unit; depth beyond 100 mm
  is written 0 = unknown), ``pose.txt`` (16 comma-separated floats per line, column-major camera-to-world, mm),
  and ``calibration.ini`` with the real release's omnidirectional fields (width height cx cy a0..a4 c d e). The
  generator's frames and depth are warped into an omni image (`write_c3vd`; default model: C3VD's own lens scaled
  to the clip's focal and principal point, `c3vd_omni_for`), so the adapter + `rectify` round trip is testable.
- ``stereomis``: ``<seq>/video.mp4`` (left stacked over right), ``StereoCalibration.ini`` ([StereoLeft] /
  [StereoRight] res_x res_y fc_x fc_y cc_x cc_y kc_0..kc_7, R_0..R_8, T_0..T_2 in mm), ``groundtruth.txt``
  (TUM: timestamp tx ty tz qx qy qz qw, metres, camera-to-world), and ``sequences.txt`` (header + one
  ``<sequence>,<stride>`` line per sequence folder, stride 1) at the dataset root.
- ``mono``: ``videos/videoNN.mp4`` (Cholec80 / AutoLaparo style), left view only, no ground truth.
"""

from __future__ import annotations

import configparser
import io
import json
import logging
import tarfile
from pathlib import Path

import cv2
import numpy as np
import tifffile

from endo3r.backends.omni import cam2world, scaled
from endo3r.data._common import invert_rigid, rotation_to_quat, write_image_rgb
from endo3r.data._render_camera import pixel_rays
from endo3r.data._video import write_video
from endo3r.data.schema import OmniCamera
from endo3r.data.synthetic import SyntheticClip
from pipeline.progress import progress_bar

log = logging.getLogger(__name__)

LAYOUTS = ("scared", "hamlyn", "c3vd", "stereomis", "mono")

C3VD_DEPTH_SCALE_MM = 100.0 / 65535.0
"""Millimetres per uint16 unit of a C3VD depth TIFF (0..100 mm over the full 16-bit range)."""

C3VD_OMNI = OmniCamera(
    width=1350,
    height=1080,
    cx=679.544839263292,
    cy=543.975887548343,
    a0=769.243600037458,
    a2=-0.000812770624150226,
    a3=6.25674244578925e-07,
    a4=-1.19662182144280e-09,
    c=0.999986882249990,
)
"""C3VD's omnidirectional calibration as seen in third-party loaders (DurrLab/C3VD config fields; d, e not given: 0)."""


def write_layout(
    clip: SyntheticClip, layout: str, out_dir: Path, *, index: int = 1, archives: bool = True, progress: bool = True
) -> Path:
    """Write `clip` as one sequence in a dataset's real layout under `out_dir`.

    Args:
        clip: the clip to write (T frames of H x W; H and W even for the mp4 layouts).
        layout: one of `LAYOUTS`.
        out_dir: dataset root to write into (created if needed).
        index: number used in the sequence's folder / file name (SCARED dataset N with keyframe 1, Hamlyn
            rectifiedNN, C3VD ``seqN``, StereoMIS ``PN``, mono ``videoNN``).
        archives: SCARED only: write ``frame_data`` / ``scene_points`` as ``.tar.gz`` (True) or folders.
        progress: show a bar over the frames of the per-frame writers (clips of 50 frames or more).

    Returns:
        The sequence folder (for ``mono``: the video file).
    """
    writers = {
        "scared": lambda: _write_scared(clip, Path(out_dir), index, archives, progress),
        "hamlyn": lambda: _write_hamlyn(clip, Path(out_dir), index, progress),
        "c3vd": lambda: write_c3vd(clip, Path(out_dir), index, progress=progress),
        "stereomis": lambda: _write_stereomis(clip, Path(out_dir), index),
        "mono": lambda: _write_mono(clip, Path(out_dir), index),
    }
    if layout not in writers:
        raise ValueError(f"unknown layout {layout!r}; expected one of {list(LAYOUTS)}")
    if len(clip) < 1:
        raise ValueError("clip has no frames")
    path = writers[layout]()
    log.info("wrote %d frames in %s layout to %s", len(clip), layout, path)
    return path


def _stacked(clip: SyntheticClip):
    for left, right in zip(clip.left, clip.right):
        yield np.concatenate([left, right], axis=0)


def _progress(n: int, what: str, progress: bool):
    # A short clip writes in a blink: its bar would only clutter test output.
    return progress_bar(range(n), desc=what, leave=False, disable=not progress or n < 50)


def left_pointmap(clip: SyntheticClip, t: int) -> np.ndarray:
    """(H, W, 3) float32 XYZ (mm) of frame t's left depth in the left camera; zeros where depth is unknown.

    Depth belongs to the raw (distorted) pixel grid, so each pixel's ray comes from undistorting it.
    """
    h, w = clip.depth.shape[1:]
    # the renderer's own rays (undistorted to convergence; cv2.undistortPoints' 5 default iterations leave ~1e-3 px)
    rays = pixel_rays(clip.stereo.K_left, clip.stereo.dist_left, w, h)
    z = clip.depth[t].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0.0)
    xyz = np.stack([rays[..., 0] * z, rays[..., 1] * z, z], axis=-1).astype(np.float32)
    # Z must survive exactly: it is the depth GT readers take from the third channel.
    xyz[..., 2] = np.where(valid, clip.depth[t], 0.0).astype(np.float32)
    return xyz


def _tar_add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mode = 0o644
    tar.addfile(info, io.BytesIO(data))


def _write_members(folder: Path, items, archive: bool) -> None:
    """Write (name, bytes) items into `folder`, or into `folder.tar.gz` (sorted members, no leading folder)."""
    if archive:
        folder.parent.mkdir(parents=True, exist_ok=True)
        with tarfile.open(folder.with_name(folder.name + ".tar.gz"), "w:gz") as tar:
            for name, data in items:
                _tar_add(tar, name, data)
    else:
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in items:
            (folder / name).write_bytes(data)


def _tiff_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr)
    return buf.getvalue()


def _write_scared(clip: SyntheticClip, out_dir: Path, index: int, archives: bool, progress: bool) -> Path:
    st = clip.stereo
    seq = out_dir / f"dataset_{index}" / "keyframe_1"
    data = seq / "data"
    data.mkdir(parents=True, exist_ok=True)
    h, w = clip.left.shape[1:3]

    fs = cv2.FileStorage(str(seq / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", np.asarray(st.R, dtype=np.float64))
    fs.write("T", np.asarray(st.T, dtype=np.float64).reshape(3, 1))
    fs.write("D1", np.asarray(st.dist_left, dtype=np.float64).reshape(1, -1))
    fs.write("D2", np.asarray(st.dist_right, dtype=np.float64).reshape(1, -1))
    fs.write("K1", np.asarray(st.K_left, dtype=np.float64))
    fs.write("K2", np.asarray(st.K_right, dtype=np.float64))
    fs.release()

    # Keyframe files: the keyframe is frame 0 of the clip.
    write_image_rgb(seq / "Left_Image.png", clip.left[0])
    write_image_rgb(seq / "Right_Image.png", clip.right[0])
    key_xyz = left_pointmap(clip, 0)
    key_xyz[key_xyz[..., 2] == 0] = np.nan
    tifffile.imwrite(seq / "left_depth_map.tiff", key_xyz)

    write_video(data / "rgb.mp4", _stacked(clip), clip.fps)

    calib = {
        "KL": np.asarray(st.K_left).tolist(),
        "KR": np.asarray(st.K_right).tolist(),
        "DL": [np.asarray(st.dist_left, dtype=np.float64).ravel().tolist()],
        "DR": [np.asarray(st.dist_right, dtype=np.float64).ravel().tolist()],
        "R": np.asarray(st.R).tolist(),
        "T": np.asarray(st.T, dtype=np.float64).reshape(3, 1).tolist(),
    }
    T_w_key = np.asarray(clip.T_wc[0], dtype=np.float64)

    def frame_data():
        for t in range(len(clip)):
            # world -> camera of frame t, with the keyframe's camera as world.
            pose = invert_rigid(np.asarray(clip.T_wc[t], dtype=np.float64)) @ T_w_key
            doc = {"camera-calibration": calib, "camera-pose": pose.tolist()}
            yield f"frame_data{t:06d}.json", json.dumps(doc, indent=1).encode()

    def scene_points():
        for t in _progress(len(clip), "scene_points", progress):
            xyz = np.concatenate([left_pointmap(clip, t), np.zeros((h, w, 3), np.float32)], axis=0)
            yield f"scene_points{t:06d}.tiff", _tiff_bytes(xyz)

    _write_members(data / "frame_data", frame_data(), archives)
    _write_members(data / "scene_points", scene_points(), archives)
    return seq


def _write_hamlyn(clip: SyntheticClip, out_dir: Path, index: int, progress: bool) -> Path:
    st = clip.stereo
    rectified = (
        np.allclose(st.R, np.eye(3), atol=1e-9)
        and np.allclose(st.dist_left, 0.0)
        and np.allclose(st.dist_right, 0.0)
        and np.allclose(st.K_left, st.K_right)
        and np.allclose(np.asarray(st.T)[1:], 0.0, atol=1e-9)
    )
    if not rectified:
        raise ValueError(
            "hamlyn layout needs a rectified rig (R = I, zero distortion, K_left == K_right, baseline along x); "
            'generate the clip with rig="rectified"'
        )
    seq = out_dir / f"rectified{index:02d}"
    for sub in ("image01", "image02", "depth01"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    np.savetxt(seq / "intrinsics.txt", np.asarray(st.K_left, dtype=np.float64), fmt="%.17g")
    ext = np.hstack([np.asarray(st.R, dtype=np.float64), np.asarray(st.T, dtype=np.float64).reshape(3, 1)])
    np.savetxt(seq / "extrinsics.txt", ext, fmt="%.17g")
    for t in _progress(len(clip), "hamlyn", progress):
        name = f"{t:010d}"
        write_image_rgb(seq / "image01" / f"{name}.jpg", clip.left[t])
        write_image_rgb(seq / "image02" / f"{name}.jpg", clip.right[t])
        depth = np.where(np.isfinite(clip.depth[t]), clip.depth[t], 0.0)
        depth_mm = np.clip(np.round(depth), 0, 65535).astype(np.uint16)
        if not cv2.imwrite(str(seq / "depth01" / f"{name}.png"), depth_mm):
            raise OSError(f"{seq / 'depth01' / name}.png: cv2.imwrite failed")
    return seq


def c3vd_omni_for(clip: SyntheticClip) -> OmniCamera:
    """C3VD's lens (`C3VD_OMNI`) scaled to the clip's focal (fx) and principal point, at the clip's size."""
    h, w = clip.left.shape[1:3]
    K = np.asarray(clip.K, dtype=np.float64)
    return scaled(C3VD_OMNI, focal=float(K[0, 0]), cx=float(K[0, 2]), cy=float(K[1, 2]), width=w, height=h)


def omni_from_clip_maps(clip: SyntheticClip, omni: OmniCamera) -> tuple[np.ndarray, np.ndarray]:
    """`cv2.remap` maps that render the omni image from the clip's raw left view (its K and lens distortion).

    Each omni pixel's ray (`cam2world`) is projected into the clip's camera; rays behind it or outside its field of
    view (whose distorted projection could fold back into the image) get -1, i.e. black / unknown depth.

    Returns:
        map_x, map_y: (omni.height, omni.width) float32.
    """
    h, w = clip.left.shape[1:3]
    K = np.asarray(clip.K, dtype=np.float64)
    dist = np.asarray(clip.stereo.dist_left, dtype=np.float64).ravel()
    u, v = np.meshgrid(np.arange(omni.width, dtype=np.float64), np.arange(omni.height, dtype=np.float64))
    rays = cam2world(omni, np.stack([u, v], axis=-1)).reshape(-1, 3)
    front = rays[:, 2] > 1e-6
    xy = np.where(front[:, None], rays[:, :2] / np.where(front, rays[:, 2], 1.0)[:, None], 0.0)
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64).reshape(-1, 1, 2)
    r_lim = 1.02 * np.linalg.norm(cv2.undistortPoints(corners, K, dist).reshape(-1, 2), axis=1).max()
    pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    pix = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    ok = front & (np.linalg.norm(xy, axis=1) <= r_lim)
    ok &= (pix[:, 0] >= 0) & (pix[:, 0] <= w - 1) & (pix[:, 1] >= 0) & (pix[:, 1] <= h - 1)
    pix[~ok] = -1.0
    shape = (omni.height, omni.width)
    return pix[:, 0].reshape(shape).astype(np.float32), pix[:, 1].reshape(shape).astype(np.float32)


def write_c3vd(
    clip: SyntheticClip, out_dir: Path, index: int = 1, omni: OmniCamera | None = None, progress: bool = True
) -> Path:
    """Write `clip` in the C3VD layout as seen through an omnidirectional camera at the clip's camera centre.

    Images are resampled bilinearly, depth by nearest neighbour; the depth written is the z-depth of the clip's
    camera, which is the omni camera's z (same centre and axes). Poses are unchanged for the same reason.

    Args:
        clip: the generator's clip (pinhole, possibly with lens distortion).
        out_dir: dataset root.
        index: sequence folder ``seq{index}``.
        omni: the omni model to render with (its width/height = the written image size); default `c3vd_omni_for`.
        progress: show a bar over the frames (clips of 50 frames or more).

    Returns:
        The sequence folder.
    """
    omni = c3vd_omni_for(clip) if omni is None else omni
    seq = out_dir / f"seq{index}"
    seq.mkdir(parents=True, exist_ok=True)
    cfg = configparser.ConfigParser()
    fields = {k: repr(float(getattr(omni, k))) for k in ("cx", "cy", "a0", "a1", "a2", "a3", "a4", "c", "d", "e")}
    cfg["intrinsics"] = {"model": "omnidirectional", "width": str(omni.width), "height": str(omni.height), **fields}
    with open(seq / "calibration.ini", "w") as f:
        cfg.write(f)
    with open(seq / "pose.txt", "w") as f:
        for T in clip.T_wc:
            f.write(",".join(repr(float(v)) for v in np.asarray(T, dtype=np.float64).T.ravel()) + "\n")
    mx, my = omni_from_clip_maps(clip, omni)
    for t in _progress(len(clip), "c3vd", progress):
        image = cv2.remap(clip.left[t], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        write_image_rgb(seq / f"{t}_color.png", image)
        d = np.where(np.isfinite(clip.depth[t]), clip.depth[t], 0.0).astype(np.float32)
        d = cv2.remap(d, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float64)
        units = np.round(d / C3VD_DEPTH_SCALE_MM)
        units[(units >= 65535) | (d <= 0)] = 0  # the ceiling and beyond: unknown (the reader's saturated_is_unknown)
        tifffile.imwrite(seq / f"{t:04d}_depth.tiff", units.astype(np.uint16))
    return seq


def _write_stereomis(clip: SyntheticClip, out_dir: Path, index: int) -> Path:
    st = clip.stereo
    name = f"P{index}"
    seq = out_dir / name
    seq.mkdir(parents=True, exist_ok=True)
    h, w = clip.left.shape[1:3]

    cfg = configparser.ConfigParser()
    for section, K, dist in (("StereoLeft", st.K_left, st.dist_left), ("StereoRight", st.K_right, st.dist_right)):
        kc = np.zeros(8)
        d = np.asarray(dist, dtype=np.float64).ravel()
        if d.size > 8:
            raise ValueError(f"stereomis layout stores at most 8 distortion coefficients, got {d.size}")
        kc[: d.size] = d
        K = np.asarray(K, dtype=np.float64)
        sec = {"res_x": str(w), "res_y": str(h), "fc_x": repr(float(K[0, 0])), "fc_y": repr(float(K[1, 1]))}
        sec.update({"cc_x": repr(float(K[0, 2])), "cc_y": repr(float(K[1, 2]))})
        sec.update({f"kc_{i}": repr(float(v)) for i, v in enumerate(kc)})
        cfg[section] = sec
    cfg["StereoRight"].update({f"R_{i}": repr(float(v)) for i, v in enumerate(np.asarray(st.R).ravel())})
    cfg["StereoRight"].update({f"T_{i}": repr(float(v)) for i, v in enumerate(np.asarray(st.T).ravel())})
    with open(seq / "StereoCalibration.ini", "w") as f:
        cfg.write(f)

    with open(seq / "groundtruth.txt", "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw (camera to world, metres)\n")
        for ts, T in zip(clip.timestamps, clip.T_wc):
            T = np.asarray(T, dtype=np.float64)
            vals = [float(ts), *(T[:3, 3] / 1000.0), *rotation_to_quat(T[:3, :3])]
            f.write(" ".join(repr(float(v)) for v in vals) + "\n")
    write_video(seq / "video.mp4", _stacked(clip), clip.fps)

    listing = out_dir / "sequences.txt"
    rows: dict[str, str] = {}  # sequence -> its stride, as the release lists them
    if listing.is_file():
        for ln in listing.read_text().splitlines()[1:]:
            if ln.strip():
                seq_name, _, stride = ln.partition(",")
                rows[seq_name.strip()] = stride.strip() or "1"
    rows.setdefault(name, "1")  # the clip's every frame is a frame of the sequence
    listing.write_text("sequence,stride\n" + "".join(f"{n},{k}\n" for n, k in rows.items()))
    return seq


def _write_mono(clip: SyntheticClip, out_dir: Path, index: int) -> Path:
    return write_video(out_dir / "videos" / f"video{index:02d}.mp4", iter(clip.left), clip.fps)
