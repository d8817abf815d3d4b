"""Interactive 3D viewer of a finished `python -m endo3r.reconstruct` folder, in the browser (viser).

CLI: ``python -m endo3r.export.view DIR [--port 8080] [--max-points N] [--stride K]``

It shows the fused cloud (points.ply, a uniform random subset of at most `--max-points`), the camera trajectory as a
line, a frustum per camera with its frame as the image, and a frame slider: the selected frame's own cloud (its
depth/{i:06d}.npy unprojected with K and T_wc at every `--stride`-th pixel, coloured by images/{i:06d}.png) and its
frustum, drawn in a highlight colour. The folder only holds confident points in points.ply and no confidence maps, so
there is no confidence threshold to adjust here; the GUI toggles the fused cloud, the frame cloud, the frustums and
the trajectory instead.

Frames whose camera fit failed (meta.json `pose_failed_frames`; their T_wc is the last good frame's, carried over)
keep their frustum, drawn grey, so the slider's frames and the frustums still match one to one and the failures show
where along the video they happened; a "failed cameras" toggle hides them (each sits on a good frame's frustum). The
trajectory line joins the good cameras only, and the info text says how many frames failed and whether the selected
one did. A folder without the key has no failed frames.

`frustum_colors`, `trajectory_segments` and `info_text` decide what is drawn, without viser.

The geometry (`scene_for_viewer`) is plain numpy and needs no viser; `build_viewer` puts it into a running
`viser.ViserServer`, and `serve` runs one until Ctrl-C. viser (an optional dependency, the `viz` extra) is imported
only there.

Conventions: viser's camera frustums follow OpenCV's axes (+z forward, +x right, +y down; the image plane faces +z
with its top row at -y) and take the camera-to-world rotation as a wxyz quaternion and the camera centre in world
coordinates, so our `T_wc` goes in as it is, with no axis flip. Its `fov` is the vertical field of view and its
`aspect` the ratio tan(fov_x / 2) / tan(fov_y / 2). The frustum is symmetric about the optical axis, so a principal
point off the image centre is not shown (only the size of the field of view).
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from endo3r.data._common import check_K, rotation_to_quat
from endo3r.data.schema import DataError
from endo3r.export.ply import read_ply
from endo3r.export.scene import ReconstructionFolder, load_reconstruction_folder

logger = logging.getLogger(__name__)

__all__ = [
    "CameraView", "ViewerScene", "ViewerHandles", "scene_for_viewer", "frustum_colors", "trajectory_segments",
    "info_text", "build_viewer", "serve", "main",
]  # fmt: skip

VIZ_HINT = 'install the viewer\'s dependency with `pip install -e ".[viz]"` (viser)'
"""What to do when viser is missing."""

HIGHLIGHT_RGB = (255, 120, 0)
"""Colour of the selected frame's frustum."""

FRUSTUM_RGB = (40, 90, 200)
"""Colour of the other frustums."""

TRAJECTORY_RGB = (220, 30, 30)
"""Colour of the trajectory line."""

FAILED_RGB = (150, 150, 150)
"""Colour of the frustums of frames whose camera fit failed."""

FAILED_HIGHLIGHT_RGB = (90, 90, 90)
"""Colour of the selected frame's frustum when its camera fit failed."""


def wxyz_from_rotation(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) unit quaternion (w, x, y, z), the order viser's scene nodes take."""
    x, y, z, w = rotation_to_quat(R)
    return np.array([w, x, y, z], np.float64)


def frustum_fov_aspect(K: np.ndarray, size_hw: tuple[int, int]) -> tuple[float, float]:
    """viser's frustum parameters for a pinhole camera.

    Args:
        K: (3, 3) intrinsics at `size_hw`.
        size_hw: (H, W) of the image.

    Returns:
        (fov, aspect): the vertical field of view 2 atan(H / (2 fy)) in radians, and tan(fov_x / 2) / tan(fov_y / 2)
        = (W / fx) / (H / fy), which viser multiplies into the vertical half-extent to get the horizontal one
        (W / H only when fx == fy).

    Raises:
        ValueError: `K` fails `check_K` (a focal that is not positive would give no frustum, or a mirrored one).
    """
    H, W = size_hw
    K = check_K(K, "K")
    fx, fy = float(K[0, 0]), float(K[1, 1])
    return 2.0 * float(np.arctan(H / (2.0 * fy))), (W / fx) / (H / fy)


def unproject_depth(depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray, stride: int = 1) -> tuple[np.ndarray, ...]:
    """World points of a z-depth map at every `stride`-th pixel with a finite, positive depth.

    Args:
        depth: (H, W) z-depth in the camera (NaN where unknown, e.g. outside the field of view).
        K: (3, 3) intrinsics, pixel centres at integer coordinates.
        T_wc: (4, 4) camera-to-world.
        stride: pixel step in both directions.

    Returns:
        xyz (M, 3) float64 world points, and their pixel rows v (M,) and columns u (M,) in the full-size image.
    """
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    d = depth[::stride, ::stride].astype(np.float64)
    ok = np.isfinite(d) & (d > 0)  # depth <= 0 would put a point at or behind the camera centre
    v, u, d = v[ok], u[ok], d[ok]
    pix = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64)
    cam = np.linalg.solve(np.asarray(K, np.float64), pix.T).T * d[:, None]  # K^-1 keeps any skew term
    return cam @ T_wc[:3, :3].T + T_wc[:3, 3], v, u


def subsample_uniform(n: int, max_n: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of a uniform random subset of min(n, max_n) of n items (all of them when n <= max_n)."""
    if max_n < 1:
        raise ValueError(f"max_points: expected >= 1, got {max_n}")
    if n <= max_n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_n, replace=False))


@dataclass
class CameraView:
    """One frame's camera, as viser's frustum takes it."""

    index: int
    """The frame index (the number in images/{index:06d}.png)."""
    T_wc: np.ndarray
    """(4, 4) float64 camera-to-world (OpenCV axes, model units)."""
    wxyz: np.ndarray
    """(4,) camera-to-world rotation as a unit quaternion (w, x, y, z)."""
    position: np.ndarray
    """(3,) camera centre in world coordinates (T_wc[:3, 3])."""
    pose_failed: bool = False
    """The camera fit failed for this frame: T_wc is the last good frame's (meta.json `pose_failed_frames`)."""


@dataclass
class ViewerScene:
    """Everything the viewer shows, read from a reconstruction folder; per-frame data is loaded on demand."""

    folder: ReconstructionFolder
    """The checked folder (K, image size, trajectory, file names)."""
    fused_xyz: np.ndarray
    """(P, 3) float32 points of points.ply, at most max_points of them."""
    fused_rgb: np.ndarray
    """(P, 3) uint8 their colours (grey when the PLY has none)."""
    fused_total: int
    """How many points points.ply holds before subsampling."""
    cameras: list[CameraView]
    """One per frame, in trajectory order."""
    fov: float
    """Vertical view angle of every frustum, radians (viser's `fov`; not the scope's field-of-view mask `fov`)."""
    aspect: float
    """tan(fov_x / 2) / tan(fov_y / 2) of every frustum."""
    fps: float
    """Frame rate of the reconstruction (meta.json): frame index / fps is a frame's time."""
    extent: float
    """Robust size of the scene (model units): a diagonal of the cloud and camera centres, for default sizes."""
    stride: int = 2
    """Pixel step of the per-frame clouds."""
    thumb_px: int = 128
    """Longest side of a frustum's image, pixels."""
    cache_frames: int = 64
    """How many frames' clouds and thumbnails are kept in memory."""
    _cache: OrderedDict = field(default_factory=OrderedDict, repr=False)
    num_failed: int = field(init=False)
    """How many frames' camera fit failed (counted once from `cameras`, so a slider step costs no scan)."""
    last_good: list[int | None] = field(init=False, repr=False)
    """Per camera: the frame number of the last camera before it whose fit succeeded (None when there is none)."""

    def __post_init__(self) -> None:
        self.num_failed = sum(c.pose_failed for c in self.cameras)
        self.last_good, good = [], None
        for cam in self.cameras:
            self.last_good.append(good)
            if not cam.pose_failed:
                good = cam.index

    def __len__(self) -> int:
        return len(self.cameras)

    def _cached(self, key: tuple, make) -> Any:
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        value = self._cache[key] = make()
        while len(self._cache) > 2 * self.cache_frames:  # a cloud and a thumbnail per frame
            self._cache.popitem(last=False)
        return value

    def image(self, k: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB input of the k-th frame (k indexes `cameras`, not the frame number)."""
        path = self.folder.root / "images" / self.folder.image_names[k]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape[:2] != self.folder.size_hw:
            got = "unreadable" if bgr is None else f"{bgr.shape[1]}x{bgr.shape[0]}"
            H, W = self.folder.size_hw
            raise DataError(f"{path}: expected a readable {W}x{H} image, got {got}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def depth(self, k: int) -> np.ndarray:
        """(H, W) float32 depth of the k-th frame from depth/{index:06d}.npy (NaN outside the field of view)."""
        path = self.folder.root / "depth" / f"{self.cameras[k].index:06d}.npy"
        depth = np.load(path)
        if depth.shape != self.folder.size_hw:
            raise DataError(f"{path}: expected a depth map of shape {self.folder.size_hw} (H, W), got {depth.shape}")
        return depth

    def thumbnail(self, k: int) -> np.ndarray:
        """The k-th frame downsized (area filter) to at most `thumb_px` on its longest side: (h, w, 3) uint8."""

        def make() -> np.ndarray:
            img = self.image(k)
            f = self.thumb_px / max(img.shape[:2])
            if f >= 1.0:
                return img
            size = (max(1, round(img.shape[1] * f)), max(1, round(img.shape[0] * f)))
            return cv2.resize(img, size, interpolation=cv2.INTER_AREA)

        return self._cached(("thumb", k), make)

    def frame_cloud(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k-th frame's own cloud: xyz (M, 3) float32 world points of every `stride`-th pixel with finite depth,
        and rgb (M, 3) uint8 their colours in images/."""

        def make() -> tuple[np.ndarray, np.ndarray]:
            xyz, v, u = unproject_depth(self.depth(k), self.folder.K, self.cameras[k].T_wc, self.stride)
            return xyz.astype(np.float32), self.image(k)[v, u]

        return self._cached(("cloud", k), make)


def _extent(points: np.ndarray) -> float:
    """A diagonal of the 1st-99th percentile box of the points (ignores stray far points); 0 for < 2 points."""
    if len(points) < 2:
        return 0.0
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo))


def scene_for_viewer(
    root: str | Path, max_points: int = 500_000, stride: int = 2, seed: int = 0, thumb_px: int = 128
) -> ViewerScene:
    """Read a reconstruction folder into what the viewer shows.

    Args:
        root: folder written by `endo3r.reconstruct` (checked by `load_reconstruction_folder`).
        max_points: the fused cloud is reduced to a uniform random subset of this many points.
        stride: per-frame clouds use every `stride`-th pixel in each direction.
        seed: seed of the subsampling.
        thumb_px: longest side of the frustum images.

    Raises:
        FileNotFoundError: a file is missing (the loader's messages; depth/{i:06d}.npy here).
        ValueError / DataError: malformed files or arguments.
    """
    if int(stride) < 1:
        raise ValueError(f"stride: expected >= 1, got {stride}")
    if int(thumb_px) < 1:
        raise ValueError(f"thumb_px: expected >= 1, got {thumb_px}")
    folder = load_reconstruction_folder(root, frame_files=False)  # each frame is checked when it is shown
    missing = [n for n in folder.image_names if not (folder.root / "depth" / n.replace(".png", ".npy")).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{folder.root / 'depth'}: missing {len(missing)} of {len(folder.image_names)} depth maps "
            f"(e.g. {missing[0].replace('.png', '.npy')}); is {folder.root} a finished reconstruction folder?"
        )
    xyz, rgb = read_ply(folder.ply)
    total = len(xyz)
    take = subsample_uniform(total, int(max_points), seed)
    xyz = np.ascontiguousarray(xyz[take], np.float32)
    rgb = np.full((len(xyz), 3), 160, np.uint8) if rgb is None else np.ascontiguousarray(rgb[take])
    cameras = [
        CameraView(
            index=int(i), T_wc=T, wxyz=wxyz_from_rotation(T[:3, :3]), position=T[:3, 3].copy(), pose_failed=bool(bad)
        )
        for i, T, bad in zip(folder.indices, folder.T_wc, folder.pose_failed, strict=True)
    ]
    fov, aspect = frustum_fov_aspect(folder.K, folder.size_hw)
    fps = float(json.loads((folder.root / "meta.json").read_text())["fps"])  # the loader checked that it is there
    centres = np.array([c.position for c in cameras])
    extent = _extent(np.concatenate([xyz.astype(np.float64), centres]))
    if extent <= 0:  # one frame and an empty cloud: size things by the first frame's depth instead
        d = np.load(folder.root / "depth" / f"{cameras[0].index:06d}.npy")
        d = d[np.isfinite(d) & (d > 0)]
        extent = float(np.median(d)) if d.size else 1.0
    logger.info(
        "%s: %d frames (%d with a failed camera fit), fused cloud %d of %d points, scene extent %.3g",
        folder.root, len(cameras), int(folder.pose_failed.sum()), len(xyz), total, extent,
    )  # fmt: skip
    return ViewerScene(
        folder=folder, fused_xyz=xyz, fused_rgb=rgb, fused_total=total, cameras=cameras, fov=fov, aspect=aspect,
        fps=fps, extent=extent, stride=int(stride), thumb_px=int(thumb_px),
    )  # fmt: skip


def frustum_colors(scene: ViewerScene, max_frustums: int = 300) -> dict[int, tuple[int, int, int]]:
    """The plain frustums to draw: position in `scene.cameras` -> RGB colour.

    Args:
        scene: from `scene_for_viewer`.
        max_frustums: at most this many (every k-th camera, from the first, when there are more).

    Returns:
        Every k-th camera with k = ceil(N / max_frustums), coloured `FRUSTUM_RGB`, or `FAILED_RGB` where its camera
        fit failed.
    """
    if int(max_frustums) < 1:
        raise ValueError(f"max_frustums: expected >= 1, got {max_frustums}")
    every = -(-len(scene) // int(max_frustums))
    return {k: FAILED_RGB if scene.cameras[k].pose_failed else FRUSTUM_RGB for k in range(0, len(scene), every)}


def trajectory_segments(scene: ViewerScene) -> np.ndarray | None:
    """The trajectory line: (S, 2, 3) float32 segments joining consecutive cameras whose fit succeeded.

    A failed frame only repeats the last good camera, so it is skipped and the line runs straight from the good
    camera before it to the good one after it. None when fewer than two cameras succeeded (nothing to join).
    """
    good = np.array([c.position for c in scene.cameras if not c.pose_failed], np.float32).reshape(-1, 3)
    if len(good) < 2:
        return None
    return np.stack([good[:-1], good[1:]], axis=1)


def info_text(scene: ViewerScene, k: int, num_points: int) -> str:
    """The info markdown shown for the k-th camera (k indexes `scene.cameras`) whose cloud has `num_points` points:
    its frame number, position and time, and, when any camera fit failed, how many and whether this one did.

    O(1) per call (a slider step): the failure count and the last good camera come precomputed with the scene."""
    cam = scene.cameras[k]
    t = cam.index / float(scene.fps)
    text = f"frame **{cam.index}** ({k + 1} of {len(scene)}), t = {t:.3f} s, {num_points} points"
    if scene.num_failed:
        text += f"  \ncamera fit failed for {scene.num_failed} of {len(scene)} frames (grey frustums)"
    if cam.pose_failed:
        before = scene.last_good[k]
        source = f"frame {before}'s" if before is not None else "a placeholder"
        text += f"  \n**this frame's camera fit failed**: it is shown with {source} camera"
    return text


def _import_viser():
    try:
        import viser
    except ImportError as err:
        raise ImportError(f"endo3r.export.view: viser is not installed; {VIZ_HINT}") from err
    return viser


@dataclass
class ViewerHandles:
    """The viser nodes and GUI of a built viewer; `show_frame` is what the frame slider calls."""

    server: Any
    """The `viser.ViserServer`."""
    scene: ViewerScene
    """What is shown."""
    fused: Any
    """Point-cloud handle of the fused cloud."""
    trajectory: Any
    """Line-segments handle of the trajectory (None when fewer than two camera fits succeeded)."""
    frustums: dict[int, Any]
    """Frustum handles by position in `scene.cameras` (every k-th camera when there are many)."""
    current: Any
    """The selected frame's frustum (highlighted, with its image)."""
    frame_cloud: Any
    """Point-cloud handle of the selected frame's own cloud."""
    gui: dict[str, Any]
    """GUI handles by name: frame, play, point_size, frustum_size, show_fused, show_frame, show_cameras,
    show_failed, show_trajectory, info."""
    selected: int = 0
    """Position in `scene.cameras` of the frame shown."""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _shown: dict[int, bool] = field(default_factory=dict, repr=False)
    """The visibility last given to each plain frustum, so a slider step touches only the ones that change."""

    def show_frame(self, k: int) -> None:
        """Show the k-th camera's cloud and move the highlighted frustum to it (k indexes `scene.cameras`)."""
        k = int(k)
        if not 0 <= k < len(self.scene):
            raise ValueError(f"frame slider: expected a position in [0, {len(self.scene) - 1}], got {k}")
        xyz, rgb = self.scene.frame_cloud(k)
        cam = self.scene.cameras[k]
        with self._lock, self.server.atomic():
            self.frame_cloud.points, self.frame_cloud.colors = xyz, rgb
            self.current.wxyz, self.current.position = cam.wxyz, cam.position
            self.current.image = self.scene.thumbnail(k)
            # the plain frustum of the selected camera would overlap the highlighted one
            self.current.color = FAILED_HIGHLIGHT_RGB if cam.pose_failed else HIGHLIGHT_RGB
            previous, self.selected = self.selected, k
            # only the frustums of the old and the new selection can change: O(1) per slider step on long videos
            self._apply_visibility((previous, k) if self._shown else self.frustums)
            self.gui["info"].content = info_text(self.scene, k, len(xyz))

    def update_frustum_visibility(self) -> None:
        """Show the plain frustums the camera toggles ask for, except the selected one's, which the highlighted
        frustum covers."""
        with self._lock:  # a toggle's callback may run while the slider's does
            self._apply_visibility(self.frustums)

    def _apply_visibility(self, keys) -> None:
        """Set the visibility of the plain frustums at `keys` (positions in `scene.cameras`) where it changes."""
        show_all, show_failed = bool(self.gui["show_cameras"].value), bool(self.gui["show_failed"].value)
        for k in keys:
            f = self.frustums.get(k)
            if f is None:  # a camera without a plain frustum (every k-th is drawn when there are many)
                continue
            want = show_all and k != self.selected and (show_failed or not self.scene.cameras[k].pose_failed)
            if self._shown.get(k) != want:
                f.visible = want  # each change is a message to every connected browser
                self._shown[k] = want

    def step(self) -> None:
        """Advance the frame slider by one (wrapping), as the play toggle does."""
        self.gui["frame"].value = (int(self.gui["frame"].value) + 1) % len(self.scene)


def build_viewer(
    server: Any,
    scene: ViewerScene,
    max_frustums: int = 300,
    point_size: float | None = None,
    frustum_scale: float | None = None,
) -> ViewerHandles:
    """Add the scene and its GUI to a running viser server.

    Args:
        server: a `viser.ViserServer`.
        scene: from `scene_for_viewer`.
        max_frustums: at most this many plain frustums (every k-th camera beyond it); the highlighted one follows the
            slider over every frame.
        point_size: initial point size in model units (default 0.3 % of the scene extent).
        frustum_scale: initial frustum size in model units (default 5 % of the scene extent).

    Returns:
        The handles; the frame slider is wired to `ViewerHandles.show_frame`, which has shown frame 0.
    """
    colors = frustum_colors(scene, max_frustums)
    ext = scene.extent
    point_size = 0.003 * ext if point_size is None else float(point_size)
    frustum_scale = 0.05 * ext if frustum_scale is None else float(frustum_scale)
    T0 = scene.cameras[0].T_wc
    up = -T0[:3, 1]  # OpenCV's y points down the image
    server.scene.set_up_direction(tuple(float(x) for x in up))
    look = np.median(scene.fused_xyz, axis=0) if len(scene.fused_xyz) else T0[:3, 3] + T0[:3, 2] * 0.5 * ext
    server.initial_camera.position = T0[:3, 3] - T0[:3, 2] * 0.6 * ext + up * 0.3 * ext
    server.initial_camera.look_at = look
    server.initial_camera.up = up
    server.initial_camera.near = 1e-3 * ext
    server.initial_camera.far = 100.0 * ext

    fused = server.scene.add_point_cloud(
        "/fused", scene.fused_xyz, scene.fused_rgb, point_size=point_size, precision="float32", point_shading="flat"
    )
    segments = trajectory_segments(scene)
    trajectory = None
    if segments is not None:
        trajectory = server.scene.add_line_segments(
            "/trajectory", segments, TRAJECTORY_RGB, thickness=3.0, thickness_units="screen"
        )
    frustums: dict[int, Any] = {}
    for k, color in colors.items():
        cam = scene.cameras[k]
        frustums[k] = server.scene.add_camera_frustum(
            f"/cameras/{cam.index:06d}", scene.fov, scene.aspect, scale=frustum_scale, thickness=1.5,
            thickness_units="screen", color=color, image=scene.thumbnail(k), format="jpeg",
            wxyz=cam.wxyz, position=cam.position,
        )  # fmt: skip
    current = server.scene.add_camera_frustum(
        "/frame/camera", scene.fov, scene.aspect, scale=frustum_scale, thickness=4.0, thickness_units="screen",
        color=HIGHLIGHT_RGB, wxyz=scene.cameras[0].wxyz, position=scene.cameras[0].position,
    )  # fmt: skip
    empty = np.zeros((0, 3), np.float32)
    frame_cloud = server.scene.add_point_cloud(
        "/frame/cloud", empty, np.zeros((0, 3), np.uint8), point_size=point_size, precision="float32",
        point_shading="flat",
    )  # fmt: skip

    gui: dict[str, Any] = {}
    with server.gui.add_folder("Frame"):
        last = max(len(scene) - 1, 1)  # viser needs max > min; a single frame disables the slider instead
        gui["frame"] = server.gui.add_slider(
            "frame", min=0, max=last, step=1, initial_value=0, disabled=len(scene) == 1
        )
        gui["play"] = server.gui.add_checkbox("play", False, hint="step through the frames")
        gui["info"] = server.gui.add_markdown("")
    with server.gui.add_folder("Show"):
        gui["show_fused"] = server.gui.add_checkbox("fused cloud", True)
        gui["show_frame"] = server.gui.add_checkbox("frame cloud", True)
        gui["show_cameras"] = server.gui.add_checkbox("all cameras", True)
        gui["show_failed"] = server.gui.add_checkbox(
            "failed cameras", True, disabled=scene.num_failed == 0,
            hint="frames whose camera fit failed (grey; each repeats the last good frame's camera)",
        )  # fmt: skip
        gui["show_trajectory"] = server.gui.add_checkbox("trajectory", True, disabled=trajectory is None)
        gui["point_size"] = server.gui.add_slider(
            "point size", min=point_size / 10, max=point_size * 10, step=point_size / 10, initial_value=point_size
        )
        gui["frustum_size"] = server.gui.add_slider(
            "camera size", min=frustum_scale / 10, max=frustum_scale * 4, step=frustum_scale / 10,
            initial_value=frustum_scale,
        )  # fmt: skip
        server.gui.add_markdown(
            f"fused cloud: {len(scene.fused_xyz)} of {scene.fused_total} points; frame clouds: pixel stride "
            f"{scene.stride}"
        )

    handles = ViewerHandles(server, scene, fused, trajectory, frustums, current, frame_cloud, gui)

    @gui["frame"].on_update
    def _(_event) -> None:
        handles.show_frame(int(gui["frame"].value))

    @gui["show_fused"].on_update
    def _(_event) -> None:
        fused.visible = bool(gui["show_fused"].value)

    @gui["show_frame"].on_update
    def _(_event) -> None:
        frame_cloud.visible = current.visible = bool(gui["show_frame"].value)

    @gui["show_cameras"].on_update
    def _(_event) -> None:
        handles.update_frustum_visibility()

    @gui["show_failed"].on_update
    def _(_event) -> None:
        handles.update_frustum_visibility()

    @gui["show_trajectory"].on_update
    def _(_event) -> None:
        if trajectory is not None:
            trajectory.visible = bool(gui["show_trajectory"].value)

    @gui["point_size"].on_update
    def _(_event) -> None:
        fused.point_size = frame_cloud.point_size = float(gui["point_size"].value)

    @gui["frustum_size"].on_update
    def _(_event) -> None:
        for f in (*frustums.values(), current):
            f.scale = float(gui["frustum_size"].value)

    for k, f in frustums.items():
        f.on_click(lambda _event, k=k: setattr(gui["frame"], "value", k))  # clicking a camera selects its frame

    handles.show_frame(0)
    return handles


def _tcp_port(text: str) -> int:
    """argparse type of --port: a TCP port number, 0 (any free one) to 65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a TCP port number, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port is 0 to 65535, got {port}")
    return port


def check_host(host: str) -> None:
    """ValueError unless this machine can listen on `host` (an address of its own, or a name of one).

    viser takes any failure to listen for a port in use and tries the next port, without end: a mistyped or foreign
    --host would leave the viewer starting forever, saying nothing.
    """
    hint = "expected an address of this machine (127.0.0.1: this machine only; 0.0.0.0: every interface)"
    try:
        candidates = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as err:
        raise ValueError(f"--host {host}: no such address or name ({err}); {hint}") from None
    failure: OSError | None = None
    for family, kind, proto, _, address in candidates:
        try:
            with socket.socket(family, kind, proto) as probe:
                probe.bind(address)  # port 0: any free one, so a port in use cannot fail it
            return
        except OSError as err:
            failure = err
    reason = failure.strerror if failure is not None else "no address to listen on"
    raise ValueError(f"--host {host}: this machine cannot listen on it ({reason}); {hint}")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def serve(
    root: str | Path,
    host: str = "127.0.0.1",
    port: int = 8080,
    max_points: int = 500_000,
    stride: int = 2,
    max_frustums: int = 300,
    play_fps: float | None = None,
) -> None:
    """Serve the viewer of a reconstruction folder until Ctrl-C (prints the URL).

    Raises:
        ValueError: `host` is not an address of this machine (`check_host`); what `scene_for_viewer` raises.

    Args:
        root: the reconstruction folder.
        host: interface to listen on. The default, this machine only, is what an SSH tunnel reaches
            (`ssh -L 8080:localhost:8080`); 0.0.0.0 serves every interface, i.e. the (surgical) scene to the network.
        port: TCP port.
        max_points: fused-cloud subsample size.
        stride: pixel step of the per-frame clouds.
        max_frustums: most plain frustums drawn.
        play_fps: frames per second of the play toggle (default: the reconstruction's fps, at most 10).
    """
    viser = _import_viser()
    check_host(host)
    scene = scene_for_viewer(root, max_points=max_points, stride=stride)
    server = viser.ViserServer(host=host, port=int(port), verbose=False)
    try:
        handles = build_viewer(server, scene, max_frustums=max_frustums)
        shown = "localhost" if host in ("0.0.0.0", "::") else host
        print(f"endo3r viewer of {scene.folder.root}: http://{shown}:{server.get_port()}  (Ctrl-C to stop)", flush=True)
        period = 1.0 / (min(float(scene.fps), 10.0) if play_fps is None else float(play_fps))
        while True:
            time.sleep(period)
            if handles.gui["play"].value and len(scene) > 1:
                handles.step()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


def main(argv: list[str] | None = None, prog: str = "python -m endo3r.export.view") -> None:
    """CLI entry (see the module docstring); `prog` is the command as the user typed it (`endo3r view` passes its
    own), which its usage and error lines name."""
    parser = argparse.ArgumentParser(prog=prog, description="Browse an endo3r.reconstruct folder in 3D (viser).")
    parser.add_argument("out_dir", type=Path, help="folder written by python -m endo3r.reconstruct (out=...)")
    parser.add_argument("--port", type=_tcp_port, default=8080, help="TCP port of the viewer (default 8080)")
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to listen on (default this machine only; 0.0.0.0 serves the scene to the whole network)",
    )
    parser.add_argument("--max-points", type=int, default=500_000, help="fused-cloud points shown (uniform subset)")
    parser.add_argument("--stride", type=int, default=2, help="pixel step of each frame's own cloud (default 2)")
    parser.add_argument("--max-frustums", type=int, default=300, help="most camera frustums drawn (every k-th)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    def view() -> None:
        serve(args.out_dir, host=args.host, port=args.port, max_points=args.max_points, stride=args.stride,
              max_frustums=args.max_frustums)  # fmt: skip

    from endo3r.cli import error_line, run_guarded

    # the exit statuses and one-line messages of every command (a bad folder 2, a file in the way 2, ...); a
    # missing viser is this command's own
    try:
        status = run_guarded(view, prog, "endo3r.export.view")  # the name its own messages start with
    except ImportError as err:
        parser.exit(2, error_line(prog, err, "endo3r.export.view") + "\n")
    if status:
        raise SystemExit(status)


if __name__ == "__main__":
    main(sys.argv[1:])
