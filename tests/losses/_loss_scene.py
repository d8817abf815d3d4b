"""Ray-cast analytic scenes for the loss tests (not a test module).

A slanted background plane, optionally with a square patch floating in front of it that translates between
frames (an "instrument"). Each frame's pointmap is the exact ray-cast in world (= frame-0 camera) coordinates,
and the forward flow is the exact projection of each frame-i surface point (moved with its surface) into frame j.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from endo3r.geometry.camera import HALF_SIZE

H, W = 24, 32
FOCAL = 30.0
PRINCIPAL_POINT = HALF_SIZE
"""The convention of these scenes' camera (`K_matrix`: (W/2, H/2)), the one their estimated K must use."""


def K_matrix() -> np.ndarray:
    """Intrinsics with the principal point at the image centre (the losses' estimate assumes it)."""
    return np.array([[FOCAL, 0.0, W / 2.0], [0.0, FOCAL, H / 2.0], [0.0, 0.0, 1.0]])


def rigid(angle: float, axis, t) -> np.ndarray:
    """4x4 transform: rotation by `angle` radians about `axis` (Rodrigues), then translation `t`."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx
    T[:3, 3] = t
    return T


def default_cameras(n: int = 3) -> np.ndarray:
    """(n, 4, 4) T_wc: frame 0 = identity, then small rotations and translations (a few pixels of flow)."""
    Ts = [np.eye(4)]
    for k in range(1, n):
        Ts.append(rigid(0.02 * k, [0.3, 1.0, 0.1], [1.5 * k, -0.8 * k, 2.0 * k]))
    return np.stack(Ts)


def _raycast(T_wc: np.ndarray, obj_shift: np.ndarray | None):
    """World points (H, W, 3) and surface id (H, W) (0 plane, 1 patch) seen by camera T_wc."""
    v, u = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    d_cam = np.stack([(u - W / 2.0) / FOCAL, (v - H / 2.0) / FOCAL, np.ones_like(u)], -1)
    d = d_cam @ T_wc[:3, :3].T
    o = T_wc[:3, 3]
    n, h = np.array([0.1, -0.05, 1.0]), 100.0  # background plane n . X = h
    s_plane = (h - n @ o) / (d @ n)
    pts = o + s_plane[..., None] * d
    sid = np.zeros((H, W), dtype=np.int64)
    if obj_shift is not None:
        s_obj = (70.0 - o[2]) / d[..., 2]  # patch on the plane z = 70
        p_obj = o + s_obj[..., None] * d
        centre = np.array([0.0, 0.0, 70.0]) + obj_shift
        inside = (np.abs(p_obj[..., 0] - centre[0]) < 12.0) & (np.abs(p_obj[..., 1] - centre[1]) < 10.0)
        inside &= (s_obj > 0) & (s_obj < s_plane)
        pts = np.where(inside[..., None], p_obj, pts)
        sid = np.where(inside, 1, sid)
    return pts, sid


def make_scene(T_wc: np.ndarray, obj_shifts: np.ndarray | None = None) -> dict:
    """Pointmaps, depth, flow and flow validity of a clip.

    Args:
        T_wc: (T, 4, 4) camera-to-world, frame 0 the identity.
        obj_shifts: (T, 3) world translation of the floating patch per frame, or None for no patch.

    Returns:
        dict of torch float64 tensors with a batch dim of 1: pts (1, T, H, W, 3), depth (1, T, H, W),
        flow (1, T-1, 2, H, W), flow_valid (1, T-1, H, W) bool, K (1, 3, 3), T_wc (1, T, 4, 4), sid (1, T, H, W).
    """
    n = len(T_wc)
    casts = [_raycast(T_wc[t], None if obj_shifts is None else obj_shifts[t]) for t in range(n)]
    pts = np.stack([c[0] for c in casts])
    sid = np.stack([c[1] for c in casts])
    depth = np.stack([((pts[t] - T_wc[t][:3, 3]) @ T_wc[t][:3, :3])[..., 2] for t in range(n)])
    flows, valids = [], []
    u = np.stack(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64), indexing="xy"), -1)
    K = K_matrix()
    for i in range(n - 1):
        P = pts[i].copy()
        if obj_shifts is not None:
            P = np.where((sid[i] == 1)[..., None], P + (obj_shifts[i + 1] - obj_shifts[i]), P)
        Tcw = np.linalg.inv(T_wc[i + 1])
        Pc = P @ Tcw[:3, :3].T + Tcw[:3, 3]
        uv = (Pc[..., :2] / Pc[..., 2:]) * FOCAL + K[:2, 2]
        flow = uv - u
        inb = (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
        # valid only where all four bilinear neighbours in frame j show the same surface (no occlusion/edges)
        x0 = np.clip(np.floor(uv[..., 0]).astype(int), 0, W - 2)
        y0 = np.clip(np.floor(uv[..., 1]).astype(int), 0, H - 2)
        same = np.ones((H, W), dtype=bool)
        for dy in (0, 1):
            for dx in (0, 1):
                same &= sid[i + 1][y0 + dy, x0 + dx] == sid[i]
        flows.append(flow.transpose(2, 0, 1))
        valids.append(inb & same)

    def t(x, dtype=torch.float64):
        return torch.as_tensor(np.asarray(x)[None], dtype=dtype)

    return {
        "pts": t(pts),
        "depth": t(depth),
        "flow": t(np.stack(flows)),
        "flow_valid": t(np.stack(valids), torch.bool),
        "K": t(K),
        "T_wc": t(T_wc),
        "sid": t(sid, torch.long),
    }
