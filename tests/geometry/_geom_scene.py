"""Small analytic scenes shared by the geometry tests (not a test module)."""

import math

import numpy as np
import torch


def rotation(angle: float, axis) -> np.ndarray:
    """Rodrigues rotation matrix about `axis` by `angle` radians."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def rigid(angle: float, axis, t) -> np.ndarray:
    """4x4 transform with rotation (angle, axis) and translation t."""
    T = np.eye(4)
    T[:3, :3] = rotation(angle, axis)
    T[:3, 3] = t
    return T


def rot_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, radians."""
    c = (np.trace(R_a @ R_b.T) - 1) / 2
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def to_t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)
