"""The camera of a synthetic sequence: its intrinsics and its hand-held arc around the objects."""

from __future__ import annotations

import math

import numpy as np

from ...camera import Intrinsics
from .scene import Scene


def synthetic_intrinsics(width: int, height: int, hfov_deg: float = 62.0) -> Intrinsics:
    return Intrinsics.from_fov(width, height, hfov_deg)


def _look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    f = target - eye
    f /= np.linalg.norm(f)
    x = np.cross(f, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, f], axis=1)
    T[:3, 3] = eye
    return T


PATHS = ("arc", "revisit")


def camera_path(seed: int, frames: int, scene: Scene, fps: float = 30.0, path: str = "arc") -> np.ndarray:
    """[F, 4, 4] T_wc: an arc around the objects at ~0.3 m/s with smooth hand-held wobble, looking at them.

    ``path="revisit"``: the same walk, but the camera turns round half-way and walks the arc back to where it
    started (the wobble goes on, so the second pass sees the room from near, not equal, poses): a map that grows with
    the scene rather than with time should hardly grow in the second half."""
    if path not in PATHS:
        raise ValueError(f"unknown camera path {path!r} ({', '.join(PATHS)})")
    rng = np.random.default_rng(seed + 7919)
    t = np.arange(frames) / fps
    radius = float(rng.uniform(2.1, 2.4))
    theta0 = float(rng.uniform(0, 2 * np.pi))
    omega = float(rng.choice([-1, 1]) * rng.uniform(0.12, 0.15))  # rad/s: ~0.3 m/s along the arc
    floor = [o.center for o in scene.objects if o.on < 0]  # stacked objects do not move the arc
    centre = np.mean(floor, axis=0) if floor else np.array([0.0, 0.0, 0.5])
    centre = np.array([centre[0], centre[1], 0.35])

    def wobble(amp: float, n: int = 3) -> np.ndarray:
        f = rng.uniform(0.15, 1.2, n)
        ph = rng.uniform(0, 2 * np.pi, n)
        a = rng.uniform(0.5, 1.0, n) * amp / np.sqrt(n)
        return (a[:, None] * np.sin(2 * np.pi * f[:, None] * t[None] + ph[:, None])).sum(axis=0)

    along = t if path == "arc" else np.minimum(t, t[-1] - t) if frames > 1 else t  # revisit: out and back
    theta = theta0 + omega * along + wobble(0.05)
    r = radius + wobble(0.12)
    eye = np.stack([r * np.cos(theta), r * np.sin(theta), 1.35 + wobble(0.1)], axis=1)
    target = centre[None] + np.stack([wobble(0.25), wobble(0.25), wobble(0.12)], axis=1)
    roll = wobble(math.radians(5))
    return np.stack([_look_at(eye[i], target[i], roll[i]) for i in range(frames)])
