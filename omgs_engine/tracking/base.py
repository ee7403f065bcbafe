"""The Frontend protocol: what every tracker (classical CPU default, MASt3R paper path) gives the rest of the system."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..camera import Intrinsics
from ..frame import Frame


class TrackStatus(str, Enum):
    INITIALIZING = "initializing"
    TRACKING = "tracking"
    LOST = "lost"
    RELOCALIZED = "relocalized"


@dataclass
class Keyframe:
    """A keyframe with its pointmap, in the keyframe's camera frame.

    image: [H, W, 3] uint8 at the tracking resolution. points: [H, W, 3] float32 camera-frame 3D points.
    confidence: [H, W] float32, 0 where the pixel has no point. T_wc: [4, 4] camera-to-world (may carry a Sim(3)
    scale on the MASt3R path; the scale is folded into the points when lifting to the world).
    """

    id: int
    frame_index: int
    timestamp: float
    image: np.ndarray
    intrinsics: Intrinsics
    T_wc: np.ndarray
    points: np.ndarray
    confidence: np.ndarray

    def world_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points_w [M, 3], colours [M, 3] float in [0, 1], confidence [M]) of the pixels that have a point."""
        valid = self.confidence > 0
        p = self.points[valid].astype(np.float64)
        pw = p @ self.T_wc[:3, :3].T + self.T_wc[:3, 3]
        return pw.astype(np.float32), self.image[valid].astype(np.float32) / 255.0, self.confidence[valid]


@dataclass
class TrackResult:
    """What the frontend answers for one frame.

    T_wc is None only while initialising (no map yet); every later frame gets a pose. ``new_keyframe`` is set when this
    frame became a keyframe; ``moved_keyframes`` maps keyframe id -> new T_wc for keyframes that bundle adjustment or
    the backend moved during this call (the mapper re-anchors their Gaussians). A call that makes several keyframes
    at once (a two-view initialisation makes both views) lists them, in order, in ``info["new_keyframes"]``;
    ``new_keyframe`` is then the last of them.
    """

    index: int
    timestamp: float
    T_wc: np.ndarray | None
    status: TrackStatus
    new_keyframe: Keyframe | None = None
    moved_keyframes: dict[int, np.ndarray] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def is_keyframe(self) -> bool:
        return self.new_keyframe is not None


@runtime_checkable
class Frontend(Protocol):
    """A monocular tracker. ``track`` is called once per frame, in order."""

    def track(self, frame: Frame) -> TrackResult: ...

    def trajectory(self) -> list[tuple[int, float, np.ndarray]]:
        """(frame index, timestamp, T_wc) for every frame that has a pose, with the latest keyframe corrections."""
        ...

    def keyframes(self) -> list[Keyframe]: ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: numpy arrays and JSON-able values only (no pickle)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...
