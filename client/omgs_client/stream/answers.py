"""What comes back for a frame (:class:`Pose`, :class:`Skipped`, :class:`FrameError`) and the stream's counters."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .. import protocol as wire
from ..errors import OmgsError, make_error


@dataclass(frozen=True)
class Pose:
    """The tracker's answer for a frame. ``T_wc`` is the [4, 4] camera-to-world pose, ``None`` while initialising."""

    seq: int
    timestamp: float
    T_wc: np.ndarray | None
    status: str  # initializing | tracking | lost | relocalized
    keyframe: bool
    provisional: bool = False  # a rotation-only pose made while initialising (refined later in /trajectory)
    pose_source: str | None = None  # tracked | device | rotation_only | motion_model
    device_pose: str | None = None  # used | down_weighted | rejected | ignored (None: the frame sent none)
    device_pose_reason: str | None = None

    kind = "pose"


@dataclass(frozen=True)
class Skipped:
    """The server skipped the frame (live mode): ``reason`` is ``stale`` or ``rate_limit``."""

    seq: int
    reason: str

    kind = "skipped"


@dataclass(frozen=True)
class FrameError:
    """The server rejected the frame (corrupt image, bad intrinsics, ...); the session goes on."""

    seq: int
    code: str
    message: str

    kind = "error"

    def to_exception(self) -> OmgsError:
        return make_error(self.code, self.message)


Answer = Pose | Skipped | FrameError


@dataclass
class StreamStats:
    sent: int = 0  # distinct frames handed to the stream
    answered: int = 0  # distinct frames answered
    poses: int = 0
    skipped: int = 0
    errors: int = 0
    keyframes: int = 0
    last_status: str | None = None
    resent: int = 0  # frame transmissions repeated after a reconnect
    duplicates_dropped: int = 0  # answers for seqs no longer pending
    reconnects: int = 0
    started_at: float = field(default_factory=time.monotonic)

    @property
    def pending(self) -> int:
        return self.sent - self.answered

    def rate(self) -> float:
        """Answered frames per second since the stream started."""
        dt = time.monotonic() - self.started_at
        return self.answered / dt if dt > 0 else 0.0

    def count(self, answer: Answer) -> None:
        """Count a frame's (first and only delivered) answer."""
        self.answered += 1
        if isinstance(answer, Pose):
            self.poses += 1
            self.last_status = answer.status
            self.keyframes += int(answer.keyframe)
        elif isinstance(answer, Skipped):
            self.skipped += 1
        else:
            self.errors += 1


def to_answer(msg: wire.PoseAnswer | wire.SkippedAnswer | wire.ErrorAnswer) -> Answer:
    if isinstance(msg, wire.PoseAnswer):
        T = None if msg.T_wc is None else np.asarray(msg.T_wc, dtype=np.float64).reshape(4, 4)
        return Pose(msg.seq, msg.timestamp, T, msg.status, msg.keyframe, msg.provisional, msg.pose_source,
                    msg.device_pose, msg.device_pose_reason)
    if isinstance(msg, wire.SkippedAnswer):
        return Skipped(msg.seq, msg.reason)
    return FrameError(int(msg.seq), msg.code, msg.message)
