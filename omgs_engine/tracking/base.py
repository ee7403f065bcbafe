"""The Frontend protocol: what every tracker (classical CPU default, MASt3R paper path) gives the rest of the system.

:class:`Keyframe` lives in :mod:`omgs_engine.keyframe` (the mapper needs it without tracking); it is re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..frame import Frame
from ..keyframe import Keyframe


class TrackStatus(str, Enum):
    INITIALIZING = "initializing"
    TRACKING = "tracking"
    LOST = "lost"
    RELOCALIZED = "relocalized"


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
    """A monocular tracker. ``track`` is called once per frame, in order.

    A frontend that works in a background thread may also have ``flush() -> {keyframe id: T_wc}`` (finish that work at
    the end of a stream and return the keyframes it moved since the last answer) and ``close()`` (stop the thread); the
    system calls them when present."""

    def track(self, frame: Frame) -> TrackResult: ...

    def trajectory(self) -> list[tuple[int, float, np.ndarray]]:
        """(frame index, timestamp, T_wc) for every frame that has a pose, with the latest keyframe corrections."""
        ...

    def keyframes(self) -> list[Keyframe]: ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: numpy arrays and JSON-able values only (no pickle)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


__all__ = ["Frontend", "Keyframe", "TrackResult", "TrackStatus"]
