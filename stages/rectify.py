"""Stage `rectify`: every sequence to the working resolution, stereo pairs rectified.

Raw stereo (SCARED, StereoMIS, EndoVis, synthetic): OpenCV `stereoRectify` + `initUndistortRectifyMap` + `remap`
from the dataset's calibration. Already rectified stereo (Hamlyn): resized. Monocular video: centre-cropped to the
working aspect ratio and resized; with a lens model (`Sequence.raw_camera()`: C3VD's omnidirectional `omni`, or
Endomapper's distorted COLMAP `colmap_camera` such as OPENCV_FISHEYE) each frame is first resampled to the pinhole
view `Frame.K` describes (`endo3r.backends.undistort.undistort_maps`: images bilinear, depth nearest; same camera
centre and axes, so z-depth and `T_wc` carry over unchanged). PINHOLE / SIMPLE_PINHOLE COLMAP cameras and other
pinhole data are used as they are. Ground truth follows the
images: `depth_gt` is moved into the rectified left frame, `T_wc` is turned by the rectifying rotation R1 and
re-based so frame 0's rectified camera is the world.

Field of view: many endoscopes image a circle on a wider sensor (Cholec80, AutoLaparo, Endomapper, Hamlyn), and
rectification or undistortion leaves black corners. `valid_area` is every pixel that sees the scene: inside the raw
image (rectifier / undistortion coverage, where there is one) AND inside the field of view detected on the rectified
left frames (`endo3r.backends.fov`: dark in every frame and connected to the border = outside), fed frame by frame in
the same pass. Downstream stages mask their labels with it (stereo_depth, optical_flow, video_depth, pack).

Output per unit: `rectify.h5` with `left` (T,H,W,3) uint8, `right` (stereo), `depth_gt` (T,H,W) float32 mm,
`T_wc` (T,4,4) float64, `timestamps` (T,), `valid_area` (1,H,W) bool (always; see above); attributes `K` (3x3 at
the working size, when known), `baseline_mm`, `R1`, `kind` (stereo / rectified / mono),
`omni` (True when an omnidirectional image was undistorted), `undistorted` (the lens model a mono sequence was
undistorted from: `omnidirectional` or the COLMAP model name).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np

from endo3r.backends.fov import FovEstimator, FovParams
from endo3r.backends.h5io import FramesH5Writer
from endo3r.backends.rectify import DEPTH_NEAREST, Rectifier, RectifyParams, crop_intrinsics, crop_resize
from endo3r.backends.undistort import undistort_maps
from endo3r.data.schema import ColmapCamera, DataError, OmniCamera, Sequence
from pipeline import StageSpec, UnitContext
from stages._io import frame_bar

NAME = "rectify"


@dataclass
class Params:
    """Keyed parameters of `rectify`."""

    width: int = 320
    """Working width (px), a multiple of the model's patch size, 16 (planning refuses others: `check_planned_params`;
    RAFT pads to its multiples of 8 itself)."""
    height: int = 256
    """Working height (px), a multiple of 16 as `width`."""
    alpha: float = 0.0
    """`cv2.stereoRectify` free scaling: 0 keeps only valid pixels, 1 keeps every source pixel."""
    fov: bool = True
    """Detect the field of view (dark surround connected to the border) and leave it out of `valid_area`."""
    dark_dn: float = FovParams.dark_dn
    """FovParams.dark_dn: grey level (0-255) below which a pixel counts as unlit."""
    blur_px: int = FovParams.blur_px
    """FovParams.blur_px: box-blur size (px, odd) before thresholding."""
    margin_px: int = FovParams.margin_px
    """FovParams.margin_px: pixels the inside is eroded by (the soft rim counts as outside)."""
    min_outside_fraction: float = FovParams.min_outside_fraction
    """FovParams.min_outside_fraction: below this outside fraction the whole frame is inside."""
    min_inside_fraction: float = FovParams.min_inside_fraction
    """FovParams.min_inside_fraction: below this inside fraction (too dark to tell) the whole frame is inside."""
    blank_spread_dn: float = FovParams.blank_spread_dn
    """FovParams.blank_spread_dn: frames whose grey levels spread less than this (no signal, a flash) are skipped."""


def fov_params(p: Params) -> FovParams | None:
    """The field-of-view detector settings of `p` (None when `fov` is off); ValueError naming the config key."""
    if not p.fov:
        return None
    names = ("dark_dn", "blur_px", "margin_px", "min_outside_fraction", "min_inside_fraction", "blank_spread_dn")
    try:
        return FovParams(**{k: getattr(p, k) for k in names})
    except ValueError as err:
        raise ValueError(f"stages.rectify.params: {err}") from err


def _rectifier(seq: Sequence, first, p: RectifyParams) -> Rectifier | None:
    if seq.stereo is not None and not seq.rectified:
        return Rectifier(seq.stereo, p)
    if seq.rectified and first.image_right is not None:
        if (err := seq.rectified_pair_error(first)) is not None:
            raise err
        h, w = first.image.shape[:2]
        return Rectifier.already_rectified(first.K, seq.baseline_mm, (w, h), p)
    return None  # monocular


def lens_name(camera: OmniCamera | ColmapCamera) -> str:
    """`omnidirectional` or the COLMAP model name: what the `undistorted` attribute records."""
    return "omnidirectional" if isinstance(camera, OmniCamera) else camera.model


class _Undistorter:
    """Resamples one sequence's raw lens frames (omni or distorted COLMAP) to the pinhole view of `Frame.K` (maps
    built once, on the first frame)."""

    def __init__(self, seq: Sequence, first, camera: OmniCamera | ColmapCamera) -> None:
        self.name = lens_name(camera)
        self.short = "omni" if isinstance(camera, OmniCamera) else camera.model  # what error messages call it
        if first.K is None:
            raise DataError(f"{seq.root}: sequence {seq.id!r} has an {self.name} model but no pinhole K")
        self.size = (int(camera.width), int(camera.height))
        self.mx, self.my, self.valid = undistort_maps(camera, first.K, self.size)
        self.fmap = cv2.convertMaps(self.mx, self.my, cv2.CV_16SC2)
        self.where = seq.root

    def __call__(self, frame) -> tuple[np.ndarray, np.ndarray | None]:
        got = (frame.image.shape[1], frame.image.shape[0])
        if got != self.size:
            raise DataError(
                f"{self.where} frame {frame.index}: image is {got}, the {self.short} model is for {self.size}"
            )
        image = cv2.remap(frame.image, *self.fmap, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        depth = None
        if frame.depth_gt is not None:
            # Nearest: depth must not blend across edges. z-depth is shared by both views (same centre and axes).
            src = np.asarray(frame.depth_gt, np.float32)
            depth = cv2.remap(src, self.mx, self.my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return image, depth


def check_params(p: Params) -> None:
    """Refuse, naming the keys, an output size no unit can be rectified to (when the dataset is planned)."""
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in (p.width, p.height)):
        raise ValueError(f"stages.rectify.params.width and height must be integers >= 1, got {p.width}x{p.height}")


def _multiples_near(value: int, step: int) -> str:
    below = value // step * step
    return f"{below} or {below + step}" if below else str(step)


MODEL_PATCH = 16
"""`endo3r.model.config.ModelConfig.patch_size`, written out rather than imported: an import would put the model's
config into this stage's strict-code key (`code=` below), so every change to it would re-rectify every dataset
(tests/stages/test_rectify_planned_size.py checks the two agree)."""


def check_planned_params(p: Params) -> None:
    """`check_params`, and the working size the network needs, when the dataset is planned (prepare, status,
    check-data, eval's key of the rectified frames); ValueError naming the key and the nearest valid values.

    Only planning asks for multiples of the patch size (16 in every configs/model/*.yaml): the stage rectifies to any
    size (its unit tests use tiny ones), but training refuses clips of another size than the model's `img_size`,
    itself a multiple of the patch, so a prepare at such a size would fill the cache with data nothing trains on,
    found only when training starts.
    """
    check_params(p)
    patch = MODEL_PATCH
    for key in ("width", "height"):
        value = getattr(p, key)
        if value % patch:
            raise ValueError(
                f"stages.rectify.params.{key}={value} is not a multiple of {patch}, the model's patch size (training "
                f"needs clips at the model's img_size, in whole patches); nearest: {_multiples_near(value, patch)}"
            )


def run_unit(ctx: UnitContext) -> dict:
    seq: Sequence = ctx.inputs["raw"]
    p = ctx.params
    check_params(p)
    size = (p.width, p.height)
    rp = RectifyParams(width=p.width, height=p.height, alpha=p.alpha)
    frames = seq.frames()
    first = next(frames, None)
    if first is None:
        raise DataError(f"{seq.root}: sequence {seq.id!r} has no frames")
    rect = _rectifier(seq, first, rp)
    R1 = np.eye(3) if rect is None else np.asarray(rect.R1, np.float64)
    attrs: dict = {"kind": "mono" if rect is None else ("rectified" if rect.identity else "stereo")}
    if rect is not None:
        attrs.update(K=rect.K_rect, baseline_mm=rect.baseline_mm, R1=R1)
    fov = fov_params(p)
    fov_est = FovEstimator(fov) if fov is not None else None
    lens = seq.raw_camera() if rect is None else None
    undistort = _Undistorter(seq, first, lens) if lens is not None else None
    if undistort is not None:
        attrs["undistorted"] = undistort.name
        if isinstance(lens, OmniCamera):
            attrs["omni"] = True
    counts = dict.fromkeys(("left", "depth_gt", "T_wc", "timestamps"), 0)
    rebase = None  # frame 0's rectified camera-to-world, inverted: the world of the output poses
    dtypes = {"depth_gt": "float32", "T_wc": "float64", "timestamps": "float64"}
    # Frames stream into the file: a long video never has to fit in memory.
    with FramesH5Writer(ctx.out_dir / f"{NAME}.h5", dtypes=dtypes) as out:
        frames = itertools.chain([first], frames)
        bar = frame_bar(frames, total=len(seq), desc=f"rectify {seq.id}", progress=ctx.progress)
        for frame in bar:
            where = f"{seq.root} frame {frame.index}"
            if rect is not None:
                if frame.image_right is None:
                    raise DataError(f"{where}: stereo sequence frame has no right image")
                try:
                    left, right = rect.rectify_pair(frame.image, frame.image_right)
                except ValueError as err:  # a raw frame that does not fit the calibration is a data problem
                    raise DataError(f"{where}: {err}") from err
                out.append("right", right[None])
                depth = None if frame.depth_gt is None else rect.rectify_depth(frame.depth_gt)
            else:
                image, depth = (frame.image, frame.depth_gt) if undistort is None else undistort(frame)
                h, w = image.shape[:2]
                left = crop_resize(image, (p.height, p.width), cv2.INTER_AREA)
                if frame.K is not None and "K" not in attrs:
                    attrs["K"] = crop_intrinsics(frame.K, (w, h), size)
                if depth is not None:
                    # 0 = unknown, as rectify_depth gives on the stereo path: NaN / inf / <= 0 never become labels.
                    depth = np.asarray(depth, np.float32)
                    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))
                    depth = crop_resize(depth, (p.height, p.width), DEPTH_NEAREST)
            out.append("left", left[None])
            counts["left"] += 1
            if fov_est is not None:
                fov_est.update(left)
            if depth is not None:
                out.append("depth_gt", depth[None])
                counts["depth_gt"] += 1
            if frame.T_wc is not None:
                T = rectified_T_wc(frame.T_wc, R1)
                rebase = np.linalg.inv(T) if rebase is None else rebase
                out.append("T_wc", (rebase @ T)[None])
                counts["T_wc"] += 1
            if frame.timestamp is not None:
                out.append("timestamps", np.asarray([frame.timestamp], np.float64))
                counts["timestamps"] += 1
        n = counts["left"]
        for name in ("depth_gt", "T_wc", "timestamps"):
            if counts[name] and counts[name] != n:
                raise DataError(f"{seq.root}: {name} is given for {counts[name]} of {n} frames of {seq.id!r}")
        if rect is not None:
            covered = np.asarray(rect.valid_left, bool)
        elif undistort is not None:
            covered = crop_resize(undistort.valid.astype(np.uint8), (p.height, p.width), DEPTH_NEAREST) > 0
        else:
            covered = np.ones((p.height, p.width), bool)
        inside = fov_est.mask if fov_est is not None else np.ones_like(covered)
        out.append("valid_area", (covered & inside)[None])
        out.attrs.update(attrs)
    has = {"has_depth_gt": counts["depth_gt"] > 0, "has_T_wc": counts["T_wc"] > 0}
    info = {"n_frames": n, "kind": attrs["kind"], **has, "fov_fraction": round(float(inside.mean()), 4)}
    video = (getattr(seq, "meta", None) or {}).get("segment_of")
    if video:  # a segment of a longer video (Endomapper): training holds the video's segments out together
        info["video"] = str(video)
    return info


def rectified_T_wc(T_wc: np.ndarray, R1: np.ndarray) -> np.ndarray:
    """Camera-to-world of the rectified left camera: X_rect = R1 X_raw, so T_wc diag(R1^T, 1).

    Args:
        T_wc: (4, 4) raw left camera-to-world.
        R1: (3, 3) rectifying rotation of the left camera.
    """
    M = np.eye(4)
    M[:3, :3] = np.asarray(R1).T
    return np.asarray(T_wc, np.float64) @ M


SPEC = StageSpec(
    name=NAME,
    # 2: monocular sequences with an omnidirectional model (C3VD) are undistorted to a pinhole view first, so their
    # images, depth_gt and K change meaning (version 1 read the omni image as a pinhole with fx = fy = |a0|).
    # 3: `valid_area` is always written and also leaves out the detected field of view (the dark surround of a
    # scope's image circle, black corners): downstream labels are masked with it, so their meaning changes too.
    # 4: monocular / omni `depth_gt` and the omni coverage are resized by pixel centres (INTER_NEAREST_EXACT), so
    # they sit where `K` says; INTER_NEAREST shifted them by up to half a working pixel up and to the left. Their
    # non-finite or negative depth_gt is 0 (unknown), as on the stereo path.
    # 5: monocular sequences with a distorted COLMAP camera (Endomapper: OPENCV_FISHEYE, SIMPLE_RADIAL, RADIAL,
    # OPENCV, ...) are undistorted to the pinhole view of `Frame.K` (version 4 stored the distorted image with that K,
    # ~28 px off at the border for a typical fisheye), and their valid_area leaves out pixels without a source. Output
    # of every other dataset (stereo, pinhole mono, PINHOLE / SIMPLE_PINHOLE COLMAP, C3VD omni) is unchanged, apart
    # from the new `undistorted` attribute; the bump only re-keys the cache.
    # 6: already-rectified stereo (Hamlyn) whose aspect differs from the working size's is centre-cropped to it, as
    # monocular frames are (version 5 resized it whole: Hamlyn's 640x288 pairs had pixels 1.78 times taller than
    # wide, fy != fx in `K`); 5:4 rectified pairs and every other kind of sequence are unchanged.
    # Not bumped for the adapter fixes of session 8 (C3VD raw 65535 and Hamlyn depth >= 300 mm read as unknown,
    # Endomapper split at unregistered frames, stereo baselines checked to be mm): each came with a new adapter option
    # (saturated_is_unknown, max_valid_mm, min_segment_frames / frame_step, baseline_range_mm), and the resolved
    # options enter the raw fingerprint, so exactly those datasets' keys changed; a bump would re-key every dataset.
    version=6,
    inputs=("raw",),
    Params=Params,
    run_unit=run_unit,
    check_params=check_planned_params,
    code=(
        "endo3r.backends.rectify",
        "endo3r.backends.omni",
        "endo3r.backends.undistort",
        "endo3r.backends.fov",
        "endo3r.backends.h5io",
        "endo3r.data.schema",
        "stages._io",
    ),
)
