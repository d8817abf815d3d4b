"""Analytic scene of the synthetic endoscope: deforming tissue cavity, rigid instrument, camera trajectory.

Everything here is a closed-form function of time, so the ground truth of any frame (and the motion of any
surface point between frames) is exact. Coordinates are the world frame (= left camera at t = 0), in mm.

Tissue. An elongated cavity around `center` with semi-axes `axes`. In normalised coordinates
q = (X - center) / axes the wall is the star-shaped surface |q| = rho(u, t), u = q / |q|, with
rho(u, t) = (1 + h(u)) (1 + beta(t)) + P(t) g(u, t): h is a fixed smooth relief (random Fourier features on the
sphere), beta the breathing scale and P g a Gaussian bulge where the instrument tip presses the wall. All motion is
radial in normalised coordinates, so the direction u is the material coordinate of a surface point.

Instrument. A cylindrical shaft with a two-jaw tip, pivoting about a trocar point on the wall (a remote centre of
motion) and sliding in and out along its axis, so it enters, crosses and leaves the view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass
class TissueState:
    """Deformation parameters of the tissue at one instant."""

    beta: float
    """Breathing scale: the relief is multiplied by (1 + beta)."""
    push: float
    """Amplitude P of the instrument bulge, in normalised radius units (0 when nothing touches)."""
    push_dir: np.ndarray
    """(3,) unit material direction at the centre of the bulge."""
    push_width: float
    """Angular width sigma of the bulge (rad)."""


class TissueShape:
    """The cavity wall: fixed relief, breathing and the instrument bulge (see the module docstring)."""

    def __init__(
        self,
        rng: np.random.Generator,
        center: np.ndarray,
        axes: np.ndarray,
        relief: float,
        breathing_mm: float,
        breathing_hz: float,
        push_width: float,
        n_terms: int = 6,
    ) -> None:
        self.center = np.asarray(center, np.float64)
        self.axes = np.asarray(axes, np.float64)
        dirs = _unit(rng.normal(size=(n_terms, 3)))
        freq = rng.uniform(1.5, 5.0, size=n_terms)
        self.w = (dirs * freq[:, None]).astype(np.float32)  # (K, 3)
        amp = rng.normal(size=n_terms) / freq
        # Scale so the relief's standard deviation over the sphere is about `relief` (E[sin^2] = 1/2).
        self.a = (amp * relief / np.sqrt(0.5 * np.sum(amp**2))).astype(np.float32)  # (K,)
        self.phase = rng.uniform(0, 2 * np.pi, size=n_terms).astype(np.float32)
        self.breathing_amp = breathing_mm / float(np.mean(axes))
        self.breathing_hz = breathing_hz
        self.push_width = push_width

    def relief(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Relief h(u) and its gradient in R^3.

        Points are columns (3, N): numpy is several times faster on contiguous rows than on (N, 3) reductions.

        Args:
            u: (3, N) unit directions (float32).

        Returns:
            h (N,), grad (3, N).
        """
        w = self.w
        arg = w[:, 0, None] * u[0] + w[:, 1, None] * u[1] + w[:, 2, None] * u[2] + self.phase[:, None]  # (K, N)
        h = (np.sin(arg) * self.a[:, None]).sum(axis=0)
        c = np.cos(arg) * self.a[:, None]
        grad = np.stack([(c * w[:, k, None]).sum(axis=0) for k in range(3)])
        return h, grad

    def beta(self, t: float) -> float:
        """Breathing scale at time t (s)."""
        return float(self.breathing_amp * np.sin(2.0 * np.pi * self.breathing_hz * t))

    def rho(self, u: np.ndarray, h: np.ndarray, state: TissueState) -> tuple[np.ndarray, np.ndarray | None]:
        """Wall radius rho(u) for a given relief value, and the bulge term's gradient.

        Args:
            u: (3, N) unit directions.
            h: (N,) relief at u.
            state: deformation at the instant.

        Returns:
            rho (N,), grad_push (3, N) (gradient of the bulge term only; None without a bulge).
        """
        rho = (1.0 + h) * np.float32(1.0 + state.beta)
        if state.push > 0.0:
            s2 = state.push_width**2
            c = state.push_dir.astype(np.float32)
            g = np.float32(state.push) * np.exp((c[0] * u[0] + c[1] * u[1] + c[2] * u[2] - 1.0) / np.float32(s2))
            return rho + g, (g / np.float32(s2)) * c[:, None]
        return rho, None

    def rest_point(self, u: np.ndarray) -> np.ndarray:
        """World position of material direction(s) u on the undeformed wall (beta = 0, no bulge)."""
        u = np.atleast_2d(u)
        h, _ = self.relief(u.T.astype(np.float32))
        return self.center + self.axes * (u * (1.0 + h[:, None]))

    def material_direction(self, X: np.ndarray) -> np.ndarray:
        """Material coordinate u of world points X (N, 3) on the wall."""
        return _unit((X - self.center) / self.axes)


@dataclass
class InstrumentPose:
    """Rigid pose of the instrument: X_world = R @ Y_local + tip."""

    R: np.ndarray
    """(3, 3) local -> world rotation; local +z points from the trocar towards the tip."""
    tip: np.ndarray
    """(3,) world position of the local origin (the tip)."""


class Instrument:
    """A grasper: cylindrical shaft (local z <= -jaw_len) and two ellipsoidal jaws ahead of it."""

    def __init__(
        self,
        rng: np.random.Generator,
        tissue: TissueShape,
        period_s: float,
        phase: float,
        press_mm: float,
        shaft_radius: float = 2.5,
        jaw_len: float = 7.0,
    ) -> None:
        jitter = rng.normal(scale=0.06, size=(2, 3))
        u_troc = _unit(np.array([0.72, -0.60, -0.30]) + jitter[0])
        u_target = _unit(np.array([-0.15, 0.20, 0.96]) + jitter[1])
        self.trocar = tissue.rest_point(u_troc)[0]
        target = tissue.rest_point(u_target)[0]
        self.axis0 = _unit(target - self.trocar)
        self.reach = float(np.linalg.norm(target - self.trocar)) + press_mm
        helper = np.array([0.0, 1.0, 0.0])
        self.e1 = _unit(np.cross(self.axis0, helper))
        self.e2 = np.cross(self.axis0, self.e1)
        self.period_s = period_s
        self.phase = phase
        self.sway_hz = rng.uniform(0.3, 0.5, size=2)
        self.shaft_radius = shaft_radius
        self.jaw_len = jaw_len
        self.jaw_open = np.deg2rad(14.0)
        self.jaw_axes = np.array([0.9, 1.5, jaw_len / 2.0])
        # Radius about the axis that contains shaft and jaws (hinge offset + opened jaw + its half-width).
        self.bound_radius = max(shaft_radius, 0.9 + jaw_len * np.sin(self.jaw_open) + 1.5) + 0.1

    def pose(self, t: float) -> InstrumentPose:
        """Pose at time t (s): pivot about the trocar, slide along the axis with a raised-cosine stroke."""
        phase = 2 * np.pi * self.sway_hz * t
        sway = 0.10 * (self.e1 * np.sin(phase[0]) + self.e2 * np.sin(phase[1]))
        z = _unit(self.axis0 + sway)
        x = _unit(np.cross(np.array([0.0, 1.0, 0.0]), z))
        y = np.cross(z, x)
        stroke = 0.5 * (1.0 - np.cos(2.0 * np.pi * (t / self.period_s + self.phase)))
        return InstrumentPose(R=np.stack([x, y, z], axis=1), tip=self.trocar + z * self.reach * stroke)

    def jaw_frames(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(rotation jaw -> local, centre in local) of each jaw ellipsoid."""
        frames = []
        for sign in (-1.0, 1.0):
            rot = _rot_y(sign * self.jaw_open)
            hinge = np.array([sign * 0.9, 0.0, -self.jaw_len])
            frames.append((rot, hinge + rot @ np.array([0.0, 0.0, self.jaw_len / 2.0])))
        return frames


def tissue_state(tissue: TissueShape, instrument: Instrument | None, t: float) -> TissueState:
    """Deformation at time t: breathing, plus a bulge wherever the instrument tip is beyond the wall."""
    beta = tissue.beta(t)
    if instrument is None:
        return TissueState(beta=beta, push=0.0, push_dir=np.array([0.0, 0.0, 1.0]), push_width=tissue.push_width)
    tip = instrument.pose(t).tip
    q = (tip - tissue.center) / tissue.axes
    rho_tip = float(np.linalg.norm(q))
    u = q / rho_tip
    h, _ = tissue.relief(u[:, None].astype(np.float32))
    rho_wall = (1.0 + float(h[0])) * (1.0 + beta)
    return TissueState(beta=beta, push=max(0.0, rho_tip - rho_wall), push_dir=u, push_width=tissue.push_width)


class Trajectory:
    """Smooth left-camera trajectory: back-and-forth travel along the cavity axis, sway and gentle rotation."""

    def __init__(self, rng: np.random.Generator, speed_mm_s: float, travel_mm: float, rot_deg: float) -> None:
        self.speed = speed_mm_s
        self.travel = travel_mm
        self.sway_amp = rng.uniform(1.0, 2.0, size=2)
        self.sway_hz = rng.uniform(0.1, 0.25, size=2)
        self.rot_amp = np.deg2rad(rot_deg) * rng.uniform(0.5, 1.0, size=3)
        self.rot_hz = rng.uniform(0.1, 0.3, size=3)

    def T_wc(self, t: float) -> np.ndarray:
        """(4, 4) camera-to-world at time t; identity at t = 0 (every term is a sine or 1 - cos)."""
        # Peak forward speed is `speed`: z = L/2 (1 - cos(2 v t / L)) has dz/dt = v sin(.).
        w = 2.0 * self.speed / self.travel if self.travel > 0 else 0.0
        pos = np.array(
            [
                self.sway_amp[0] * np.sin(2 * np.pi * self.sway_hz[0] * t),
                self.sway_amp[1] * np.sin(2 * np.pi * self.sway_hz[1] * t),
                0.5 * self.travel * (1.0 - np.cos(w * t)),
            ]
        )
        ang = self.rot_amp * np.sin(2 * np.pi * self.rot_hz * t)
        T = np.eye(4)
        T[:3, :3] = _rot_z(ang[2]) @ _rot_y(ang[1]) @ _rot_x(ang[0])
        T[:3, 3] = pos
        return T
