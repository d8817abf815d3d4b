"""Synthetic endoscopic stereo video with exact ground truth (the project's test data and demo input).

CONTRACT (shared by the generator, the layout writers in `endo3r.data.layouts` and the tests): `SyntheticClip`.

The scene (see `_render_scene`): an elongated, breathing tissue cavity with a procedural vessel texture fixed to the
tissue material, a grasper that pivots about a trocar, slides into view, presses the wall (which bulges under it)
and leaves, and a stereo endoscope on a smooth trajectory with a light at its tip. Every pixel is ray cast on the
raw (distorted) grid, so all ground truth belongs to that grid.

Camera realism (all off by default, so a default clip is bit-identical to one from before these effects existed):
sensor noise (Poisson shot noise + Gaussian read noise), motion blur (the average of sub-frame renders over the
shutter time, exact for camera, breathing and instrument motion and at occlusion edges, at the cost of one render
per sample), wet-film highlights (a sharp Blinn-Phong lobe on a rippled film: view-dependent glints), vignetting and
JPEG compression, and the scope's image circle (`fov_radius`: black outside a centred circle, before the noise,
like the surround of real laparoscopic video; the clip's `fov_mask` is its ground truth). They change the images
only: depth, flow, occlusion and masks stay the geometric truth of the
frame instant (with blur, the centre of the shutter interval).

CLI: `python -m endo3r.data.synthetic --out DIR --layout {scared,hamlyn,c3vd,stereomis,mono,npz} [--frames N ...]`;
every camera-realism field has a flag named after it (`--noise-photons`, `--fov-radius`, ...; see `--help`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import glob
import logging
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endo3r.data.schema import DataError, StereoCalibration
from pipeline.progress import progress_bar
from pipeline.units import process_alive

logger = logging.getLogger(__name__)

LAYOUTS = ("scared", "hamlyn", "c3vd", "stereomis", "mono", "npz")
RIGS = ("raw", "rectified")
# The camera-realism fields of SyntheticConfig (images only, all off by default); each is a CLI flag of its name.
REALISM_FIELDS = (
    "noise_photons",
    "read_noise_dn",
    "motion_blur_exposure_s",
    "motion_blur_samples",
    "specular_wet",
    "specular_wet_shininess",
    "specular_wet_slope",
    "vignetting",
    "jpeg_quality",
    "fov_radius",
    "fov_rim_px",
)


@dataclass
class SyntheticClip:
    """One rendered clip and its ground truth. T frames, H x W pixels, lengths in mm.

    All per-pixel ground truth belongs to the raw left image grid (the grid `left` is rendered on),
    including its lens distortion `stereo.dist_left`; `K` is `stereo.K_left`.
    """

    left: np.ndarray
    """(T, H, W, 3) uint8 RGB, raw left view (distorted unless the rig is ideal)."""
    right: np.ndarray
    """(T, H, W, 3) uint8 RGB, raw right view."""
    depth: np.ndarray
    """(T, H, W) float32 z-depth of the left view, mm (> 0 where the surface is hit)."""
    T_wc: np.ndarray
    """(T, 4, 4) float64 left camera -> world; world = left camera at frame 0."""
    K: np.ndarray
    """(3, 3) float64 left intrinsics."""
    stereo: StereoCalibration
    """Raw stereo calibration (X_r = R X_l + T, mm)."""
    flow_fwd: np.ndarray
    """(T-1, H, W, 2) float32 px: pixel p of frame t moves to p + flow in frame t+1."""
    occlusion: np.ndarray
    """(T-1, H, W) bool: frame-t pixel whose surface point is not visible in frame t+1. Either hidden (the first
    surface on the ray from camera t+1 towards the point lies more than 0.1 % of its depth nearer; cast through the
    scene, not read off a depth map) or out of view (behind camera t+1, or projecting outside the image area
    u in [-0.5, W - 0.5), v in [-0.5, H - 0.5): pixel centres are integers, so the outer half pixel is in view).
    Geometric truth: the scope's image circle (`fov_mask`) plays no part."""
    dynamic: np.ndarray
    """(T, H, W) bool: pixels of moving objects (the instrument); breathing (`deformation_mm`) moves all tissue too."""
    timestamps: np.ndarray
    """(T,) float64 seconds."""
    fps: float
    """Frame rate of the clip (frames per second)."""
    rectified: bool = False
    """True for the ideal rig (no distortion, R = I, same K): the pair is already rectified."""
    fov_mask: np.ndarray | None = None
    """(H, W) bool: inside the scope's image circle (both views); None = all inside."""

    def __len__(self) -> int:
        return int(self.left.shape[0])


@dataclass
class SyntheticConfig:
    """Parameters of a synthetic clip; every default gives a plausible laparoscopic/colonoscopic scene."""

    num_frames: int = 48
    """Number of frames T."""
    width: int = 320
    """Image width W (px)."""
    height: int = 256
    """Image height H (px)."""
    fps: float = 25.0
    """Frame rate (frames per second); frame i is rendered at t = i / fps."""
    seed: int = 0
    """Seed of everything random (cavity relief, texture, trajectory, instrument path, rig)."""
    speed_mm_s: float = 6.0
    """Peak camera speed along the cavity axis (mm/s)."""
    travel_mm: float = 25.0
    """Length of the back-and-forth camera travel along the cavity axis (mm)."""
    rotation_deg: float = 6.0
    """Amplitude of the camera's gentle rotation about each axis (degrees)."""
    deformation_mm: float = 1.5
    """Breathing amplitude (mm): at its peak the wall scales about the cavity centre by 1 +- deformation_mm /
    mean(cavity_axes_mm), so each wall point moves radially in proportion to its distance from the centre, about
    deformation_mm on average over the wall (1.5 with the default axes: 0.9-2.5 mm, the long axis's ends the most);
    0 disables all tissue motion but the press."""
    breathing_hz: float = 0.25
    """Breathing frequency (Hz)."""
    instrument: bool = True
    """Whether the grasper is in the scene (it also causes the local tissue press)."""
    instrument_period_s: float = 4.0
    """Duration of one enter-press-leave cycle of the instrument (s)."""
    instrument_phase: float = 0.15
    """Phase of that cycle at t = 0, in cycles (0 = fully retracted, 0.5 = deepest press)."""
    press_mm: float = 3.0
    """Overshoot of the instrument's stroke (mm): at full stroke the tip would stand press_mm past the resting-wall
    point its mean axis aims at. The axis sways (up to ~8 degrees), so the tip meets the wall elsewhere and how far
    it pushes the wall in differs: 3.0 pushes 2.7-6.2 mm past the resting wall at the deepest point (1.0-4.8 mm past
    the breathing wall; seeds 0-5), and even 0 presses while the sway or the breathing puts the tip beyond the wall."""
    push_width_deg: float = 7.0
    """Angular width of the tissue bulge under the tip (degrees of material direction)."""
    baseline_mm: float = 4.5
    """Stereo baseline (mm)."""
    stereo_rotation_deg: float = 1.0
    """Relative rotation of the right camera (degrees, raw rig only)."""
    distortion: bool = True
    """Lens distortion (k1, k2, p1, p2, k3) on both views (raw rig only)."""
    rig: str = "raw"
    """'raw' (distortion, relative rotation, different right K) or 'rectified' (ideal pair, e.g. Hamlyn)."""
    hfov_deg: float = 80.0
    """Horizontal field of view of the undistorted pinhole (degrees)."""
    cavity_axes_mm: tuple[float, float, float] = (32.0, 28.0, 60.0)
    """Semi-axes of the cavity's mean ellipsoid (x, y, z) (mm)."""
    cavity_offset_mm: float = 35.0
    """Depth of the cavity centre in front of the first camera (mm)."""
    relief: float = 0.06
    """Standard deviation of the wall relief, as a fraction of the wall radius."""
    texture_face_px: int = 384
    """Side of each cube-map face of the tissue texture (texels)."""
    vessel_trees: int = 40
    """Number of branching vessel trees on the wall."""
    light_power: float = 1000.0
    """Light intensity: a frontal white wall sqrt(light_power) mm away saturates."""
    newton_iters: int = 2
    """Newton steps of the ray / wall intersection."""
    # Camera realism: every effect below is off by default and changes the images only (never depth, flow, masks).
    noise_photons: float = 0.0
    """Photo-electrons a pixel collects at full exposure (shot noise is Poisson in them); 0 = no shot noise."""
    read_noise_dn: float = 0.0
    """Standard deviation of the Gaussian read noise (DN on the linear 8-bit scale, before the tone curve); 0 = none."""
    motion_blur_exposure_s: float = 0.0
    """Shutter time the image integrates over, centred on the frame instant (s, at most 1 / fps); 0 = no blur."""
    motion_blur_samples: int = 5
    """Sub-frame renders averaged over the shutter time (used only when motion_blur_exposure_s > 0)."""
    specular_wet: float = 0.0
    """Weight of the wet-film highlight on tissue (radiance of a glint at unit light falloff); 0 = dry, ~2 saturates."""
    specular_wet_shininess: float = 200.0
    """Blinn-Phong exponent of the wet-film highlight (larger = smaller, sharper glints)."""
    specular_wet_slope: float = 0.45
    """RMS tilt of the wet film's ripple (radians); it breaks the one broad highlight into many small glints."""
    vignetting: float = 0.0
    """Fraction of light lost at the farthest image corner (quadratic radial fall-off); 0 = none, < 1."""
    jpeg_quality: int = 0
    """JPEG quality (1..100) each image is encoded and decoded at, like a compressed video feed; 0 = no compression."""
    fov_radius: float = 0.0
    """Radius of the scope's image circle (centred, fraction of the half-diagonal, (0, 1]); black outside; 0 = off."""
    fov_rim_px: float = 2.0
    """Width of the image circle's soft rim (px; the gain falls linearly from 1 to 0 across it); 0 = a hard edge."""

    def __post_init__(self) -> None:
        if self.rig not in RIGS:
            raise ValueError(f"SyntheticConfig.rig: expected one of {RIGS}, got {self.rig!r}")
        for key in ("num_frames", "width", "height", "texture_face_px", "newton_iters", "motion_blur_samples"):
            if int(getattr(self, key)) < 1:
                raise ValueError(f"SyntheticConfig.{key}: expected a positive integer, got {getattr(self, key)!r}")
        if int(self.seed) < 0:  # numpy's generators take none; it said only "expected non-negative integer"
            raise ValueError(f"SyntheticConfig.seed: expected a non-negative integer, got {self.seed!r}")
        for key in ("fps", "instrument_period_s", "hfov_deg", "light_power"):
            if not float(getattr(self, key)) > 0:
                raise ValueError(f"SyntheticConfig.{key}: expected a positive number, got {getattr(self, key)!r}")
        if not 10.0 <= self.hfov_deg <= 140.0:
            raise ValueError(f"SyntheticConfig.hfov_deg: expected 10..140 degrees, got {self.hfov_deg}")
        if len(self.cavity_axes_mm) != 3 or min(self.cavity_axes_mm) <= 0:
            raise ValueError(f"SyntheticConfig.cavity_axes_mm: expected 3 positive lengths, got {self.cavity_axes_mm}")
        for key in (
            "deformation_mm", "travel_mm", "speed_mm_s", "press_mm", "baseline_mm",
            "noise_photons", "read_noise_dn", "motion_blur_exposure_s", "specular_wet", "specular_wet_slope",
        ):  # fmt: skip
            if not float(getattr(self, key)) >= 0:
                raise ValueError(f"SyntheticConfig.{key}: expected >= 0, got {getattr(self, key)!r}")
        if self.motion_blur_exposure_s > 1.0 / self.fps:
            raise ValueError(
                "SyntheticConfig.motion_blur_exposure_s: expected at most one frame time "
                f"(1 / fps = {1.0 / self.fps:g} s), got {self.motion_blur_exposure_s}"
            )
        if not self.specular_wet_shininess > 0:
            raise ValueError(f"SyntheticConfig.specular_wet_shininess: expected > 0, got {self.specular_wet_shininess}")
        if not 0.0 <= self.vignetting < 1.0:
            raise ValueError(f"SyntheticConfig.vignetting: expected a fraction in [0, 1), got {self.vignetting!r}")
        if not (self.jpeg_quality == 0 or 1 <= self.jpeg_quality <= 100):
            raise ValueError(f"SyntheticConfig.jpeg_quality: expected 0 (off) or 1..100, got {self.jpeg_quality!r}")
        if not (self.fov_radius == 0 or 0.0 < self.fov_radius <= 1.0):
            raise ValueError(
                f"SyntheticConfig.fov_radius: expected 0 (off) or a fraction of the half-diagonal in (0, 1], "
                f"got {self.fov_radius!r}"
            )
        if not float(self.fov_rim_px) >= 0:
            raise ValueError(f"SyntheticConfig.fov_rim_px: expected >= 0 px, got {self.fov_rim_px!r}")


@dataclass
class SyntheticFrame:
    """One frame of a clip with its ground truth, as `iter_frames` yields it."""

    index: int
    """Frame index."""
    timestamp: float
    """Seconds since the first frame."""
    left: np.ndarray
    """(H, W, 3) uint8 raw left image."""
    right: np.ndarray
    """(H, W, 3) uint8 raw right image."""
    depth: np.ndarray
    """(H, W) float32 left z-depth (mm)."""
    T_wc: np.ndarray
    """(4, 4) float64 left camera -> world."""
    dynamic: np.ndarray
    """(H, W) bool instrument pixels."""
    flow_fwd: np.ndarray | None
    """(H, W, 2) float32 flow to the next frame (None for the last frame)."""
    occlusion: np.ndarray | None
    """(H, W) bool: pixel not visible in the next frame, as `SyntheticClip.occlusion` (None for the last frame)."""
    fov_mask: np.ndarray | None = None
    """(H, W) bool inside the scope's image circle (the same for every frame and both views); None = all inside."""


def stereo_calibration(cfg: SyntheticConfig) -> StereoCalibration:
    """The rig calibration a clip of `cfg` is rendered with (cheap; no rendering)."""
    from endo3r.data._render_frame import make_stereo_calibration

    return make_stereo_calibration(cfg)


def fov_mask(cfg: SyntheticConfig) -> np.ndarray | None:
    """(H, W) bool ground-truth field of view of a clip of `cfg` (cheap; no rendering), or None when
    `fov_radius` is 0 (every pixel sees the scene)."""
    from endo3r.data._render_sensor import fov_mask as circle

    return circle(cfg.width, cfg.height, cfg.fov_radius) if cfg.fov_radius > 0 else None


def iter_frames(cfg: SyntheticConfig) -> Iterator[SyntheticFrame]:
    """Render a clip frame by frame (one frame of look-ahead for the flow), never holding the whole clip.

    Args:
        cfg: the clip parameters.

    Yields:
        `SyntheticFrame` for t = 0 .. num_frames - 1.
    """
    from endo3r.data._render_frame import SceneRenderer

    renderer = SceneRenderer(cfg)
    mask = fov_mask(cfg)
    cur = renderer.render(0)
    for i in range(cfg.num_frames):
        flow = occ = None
        nxt = None
        if i + 1 < cfg.num_frames:
            nxt = renderer.render(i + 1)
            flow, occ = renderer.flow_and_occlusion(cur, nxt)
        yield SyntheticFrame(
            index=i,
            timestamp=cur.t,
            left=cur.left,
            right=cur.right,
            depth=cur.depth,
            T_wc=cur.T_wc,
            dynamic=cur.dynamic,
            flow_fwd=flow,
            occlusion=occ,
            fov_mask=mask,
        )
        cur = nxt


def generate(cfg: SyntheticConfig, progress: bool = False) -> SyntheticClip:
    """Render a whole clip into memory.

    Args:
        cfg: the clip parameters.
        progress: show a progress bar over frames.

    Returns:
        The clip with all its ground truth.
    """
    T, H, W = cfg.num_frames, cfg.height, cfg.width
    left = np.empty((T, H, W, 3), np.uint8)
    right = np.empty((T, H, W, 3), np.uint8)
    depth = np.empty((T, H, W), np.float32)
    T_wc = np.empty((T, 4, 4), np.float64)
    dynamic = np.empty((T, H, W), bool)
    flow = np.empty((max(T - 1, 0), H, W, 2), np.float32)
    occlusion = np.empty((max(T - 1, 0), H, W), bool)
    timestamps = np.empty(T, np.float64)
    frames = iter_frames(cfg)
    for fr in progress_bar(frames, total=T, desc="synthetic frames", disable=not progress, unit="frame"):
        i = fr.index
        left[i], right[i], depth[i], T_wc[i], dynamic[i] = fr.left, fr.right, fr.depth, fr.T_wc, fr.dynamic
        timestamps[i] = fr.timestamp
        if fr.flow_fwd is not None:
            flow[i], occlusion[i] = fr.flow_fwd, fr.occlusion
    stereo = stereo_calibration(cfg)
    return SyntheticClip(
        left=left,
        right=right,
        depth=depth,
        T_wc=T_wc,
        K=stereo.K_left.copy(),
        stereo=stereo,
        flow_fwd=flow,
        occlusion=occlusion,
        dynamic=dynamic,
        timestamps=timestamps,
        fps=float(cfg.fps),
        rectified=cfg.rig == "rectified",
        fov_mask=fov_mask(cfg),
    )


_CLIP_ARRAYS = ("left", "right", "depth", "T_wc", "K", "flow_fwd", "occlusion", "dynamic", "timestamps")
_CALIB_ARRAYS = ("K_left", "dist_left", "K_right", "dist_right", "R", "T")


RENDER_LOCK = ".render.lock"
"""Lock file in a generated root, held while a process renders into it. Hidden, so no adapter lists it as a clip and
no raw fingerprint (which hashes only the files each sequence lists) sees it."""

# os.link errors of a filesystem without hard links (some FUSE / SMB mounts): fall back to a checked rename.
_NO_LINK_SUPPORT = (errno.EPERM, errno.EOPNOTSUPP, errno.ENOSYS, errno.EXDEV, errno.EMLINK)


@contextlib.contextmanager
def render_lock(root: Path) -> Iterator[None]:
    """Hold an exclusive `flock` on `<root>/RENDER_LOCK` (root and lock file created if missing) for the block.

    The shards of a batch job (a SLURM array) start on one shared raw root at once; rendering under this lock lets
    one of them render the missing sequences while the others wait, so every process then fingerprints the same
    files. The holder must re-check what is missing once it holds the lock. The kernel drops the lock when its
    holder dies, so a killed render never leaves a stale lock. The cache's lock (`pipeline.store.folder_lock`):
    a filesystem without lock support gets a warning and renders unlocked (`save_npz(replace=False)` still keeps
    the first complete file of each sequence).

    Args:
        root: the generated dataset's raw folder.
    """
    from pipeline.store import folder_lock

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with folder_lock(root / RENDER_LOCK):
        yield


def save_npz(clip: SyntheticClip, path: Path, replace: bool = True) -> Path:
    """Write a clip as the raw "synthetic" dataset format: one compressed `.npz` of plain arrays.

    Keys: every array field of `SyntheticClip`, `fps`, `rectified`, the calibration as `K_left`, `dist_left`,
    `K_right`, `dist_right`, `R`, `T` and `image_size` (W, H); `fov_mask` (H, W) bool only when the clip has one.
    Readable with `allow_pickle=False`. The file appears under `path` only once complete (temporary name, fsync,
    then a link or rename).

    Args:
        clip: the clip to write.
        path: the target `.npz` file.
        replace: replace an existing file at `path` (the CLI re-rendering a clip). False keeps an existing file
            and drops this one: a raw root's sequence, once there, is fingerprinted by its mtime, so replacing it
            (another process rendering the same seed) would change every cache key built on it.

    Returns:
        `path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: getattr(clip, k) for k in _CLIP_ARRAYS}
    arrays.update({k: np.asarray(getattr(clip.stereo, k), np.float64) for k in _CALIB_ARRAYS})
    arrays["image_size"] = np.asarray(clip.stereo.image_size, np.int64)
    arrays["fps"] = np.float64(clip.fps)
    arrays["rectified"] = np.bool_(clip.rectified)
    if clip.fov_mask is not None:
        arrays["fov_mask"] = np.asarray(clip.fov_mask, bool)
    # per process: shards of a batch job may render the same missing clip into one shared root at once
    # Not ending in .npz: a file left by a kill must not match the adapter's `*.npz` glob as a (corrupt) clip.
    _remove_stale_partials(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.partial")
    try:
        with open(tmp, "wb") as f:  # a file object: numpy appends .npz to a path without it
            np.savez_compressed(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        if replace:
            tmp.replace(path)
        else:
            _link_if_absent(tmp, path)
    finally:  # Ctrl-C included: leave nothing behind (after a link, the temporary name is a second name)
        tmp.unlink(missing_ok=True)
    return path


STALE_PARTIAL_S = 600.0
"""Seconds a `<clip>.npz.<pid>.partial` must have stood unmodified before another render of that clip removes it."""


def _remove_stale_partials(path: Path) -> None:
    """Remove the temporaries of `path` a killed render left (`kill -9` skips the cleanup; each holds a whole clip):
    unmodified for `STALE_PARTIAL_S` and of no live process here. A render on another machine over a shared root
    keeps writing (so its file's mtime moves) and is left alone."""
    now = time.time()
    for tmp in path.parent.glob(f"{glob.escape(path.name)}.*.partial"):
        pid = tmp.name[len(path.name) + 1 : -len(".partial")]
        try:
            old = now - tmp.stat().st_mtime > STALE_PARTIAL_S
            if old and pid.isdigit() and not process_alive(int(pid)):
                tmp.unlink()
                logger.info("%s: removed %s, left by a render that was killed", path.parent, tmp.name)
        except FileNotFoundError:  # another process removed it meanwhile
            continue


def _link_if_absent(tmp: Path, path: Path) -> None:
    """Give the complete file `tmp` the name `path` unless `path` exists (then `tmp` is left to be deleted)."""
    try:
        os.link(tmp, path)  # atomic and refuses an existing target, unlike a rename
    except FileExistsError:
        logger.info("%s exists already (another process wrote it); keeping it", path)
    except OSError as err:
        if err.errno not in _NO_LINK_SUPPORT:
            raise
        # No hard links here: a checked rename, safe under `render_lock` (the only writer then).
        if path.exists():
            logger.info("%s exists already (another process wrote it); keeping it", path)
        else:
            tmp.replace(path)


def load_npz(path: Path) -> SyntheticClip:
    """Read a clip written by `save_npz`; DataError naming the file and the missing key on bad input."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: missing synthetic clip (.npz written by endo3r.data.synthetic)")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise DataError(f"{path}: cannot read as .npz ({err})") from err
    with data:
        missing = [k for k in (*_CLIP_ARRAYS, *_CALIB_ARRAYS, "image_size", "fps") if k not in data.files]
        if missing:
            raise DataError(f"{path}: synthetic clip lacks key(s) {missing}")
        fields = {k: data[k] for k in _CLIP_ARRAYS}
        w, h = (int(v) for v in data["image_size"])
        stereo = StereoCalibration(*(data[k] for k in _CALIB_ARRAYS), image_size=(w, h))
        rectified = bool(data["rectified"]) if "rectified" in data.files else False
        mask = data["fov_mask"].astype(bool) if "fov_mask" in data.files else None
        if mask is not None and mask.shape != (h, w):
            raise DataError(f"{path}: 'fov_mask' has shape {mask.shape}, expected {(h, w)}")
        return SyntheticClip(stereo=stereo, fps=float(data["fps"]), rectified=rectified, fov_mask=mask, **fields)


def _parse_args(argv: list[str] | None, prog: str = "python -m endo3r.data.synthetic") -> argparse.Namespace:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--layout", choices=LAYOUTS, default="npz", help="on-disk layout to write")
    p.add_argument("--frames", type=int, default=SyntheticConfig.num_frames, help="number of frames")
    p.add_argument("--seed", type=int, default=SyntheticConfig.seed, help="random seed")
    p.add_argument("--width", type=int, default=SyntheticConfig.width)
    p.add_argument("--height", type=int, default=SyntheticConfig.height)
    p.add_argument("--fps", type=float, default=SyntheticConfig.fps)
    p.add_argument("--speed", type=float, default=SyntheticConfig.speed_mm_s, help="peak camera speed, mm/s")
    p.add_argument(
        "--deformation",
        type=float,
        default=SyntheticConfig.deformation_mm,
        help="breathing amplitude (mm, mean over the wall; see SyntheticConfig.deformation_mm)",
    )
    p.add_argument("--no-instrument", action="store_true", help="leave the instrument out")
    p.add_argument("--rig", choices=RIGS, default=None, help="stereo rig (default: raw; hamlyn forces rectified)")
    docs = _field_docs(SyntheticConfig)
    realism = p.add_argument_group("camera realism (all off by default)")
    for f in dataclasses.fields(SyntheticConfig):
        if f.name in REALISM_FIELDS:
            flag = "--" + f.name.replace("_", "-")
            realism.add_argument(flag, dest=f.name, type=type(f.default), default=f.default, help=docs.get(f.name))
    return p.parse_args(argv)


def _field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string literal under each field), for --help."""
    import ast
    import inspect

    body = ast.parse(inspect.getsource(cls)).body[0].body
    docs = {}
    for stmt, nxt in zip(body, body[1:]):
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                # argparse formats help with %: literal percent signs must be doubled.
                docs[stmt.target.id] = " ".join(nxt.value.value.split()).replace("%", "%%")
    return docs


def main(argv: list[str] | None = None, prog: str = "python -m endo3r.data.synthetic") -> Path:
    """CLI entry point: render a clip and write it in the chosen layout; returns the written path."""
    args = _parse_args(argv, prog)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.out.exists() and not args.out.is_dir():  # before rendering, not after it
        raise ValueError(f"--out {args.out}: is a file, expected a folder (new or existing)")
    rig = args.rig or ("rectified" if args.layout == "hamlyn" else "raw")
    if args.layout == "hamlyn" and rig != "rectified":
        raise ValueError("--layout hamlyn holds a rectified pair: use --rig rectified (or leave --rig out)")
    cfg = SyntheticConfig(
        num_frames=args.frames,
        seed=args.seed,
        width=args.width,
        height=args.height,
        fps=args.fps,
        speed_mm_s=args.speed,
        deformation_mm=args.deformation,
        instrument=not args.no_instrument,
        rig=rig,
        **{name: getattr(args, name) for name in REALISM_FIELDS},
    )
    logger.info("rendering %d frames at %dx%d: %s", cfg.num_frames, cfg.width, cfg.height, dataclasses.asdict(cfg))
    clip = generate(cfg, progress=True)
    if args.layout == "npz":
        out = save_npz(clip, Path(args.out) / f"sequence_{cfg.seed:04d}.npz")
    else:
        from endo3r.data.layouts import write_layout

        out = write_layout(clip, args.layout, Path(args.out))
    print(f"wrote {args.layout} layout of {len(clip)} frames to {out}")
    from endo3r.cli import next_command

    recon = args.out / "reconstruction"
    dataset = LAYOUT_DATASETS.get(args.layout)
    if dataset is not None:
        print(f"next: {next_command('check', f'dataset={dataset}', f'root={args.out}')}")
    elif args.layout == "mono":
        print(f"next: {next_command('reconstruct', f'input={out}', *_demo_weights_args(), f'out={recon}')}")
    return out


def _demo_weights_args() -> list[str]:
    """The `reconstruct` arguments of the hint's weights: the shipped demo checkpoint (its file records the tiny
    model's config), or random weights where this install has none."""
    from endo3r.cli import display_path
    from endo3r.demo import demo_weights_path

    path = demo_weights_path()
    return [f"ckpt={display_path(path)}"] if path.is_file() else ["random_init=true"]


LAYOUT_DATASETS = {"scared": "scared", "hamlyn": "hamlyn", "c3vd": "c3vd", "stereomis": "stereomis", "npz": "synthetic"}
"""Layout -> the dataset id (configs/datasets/<id>.yaml) whose adapter reads it, for the `next:` line."""


def cli(argv: list[str] | None = None) -> int:
    """`python -m endo3r.data.synthetic`: `main`, with input errors as one line and exit status 2."""
    import sys

    try:
        main(argv)
    except (ValueError, DataError, FileNotFoundError, FileExistsError, NotADirectoryError, PermissionError) as err:
        print(f"python -m endo3r.data.synthetic: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
