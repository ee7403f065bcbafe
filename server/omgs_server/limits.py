"""Per-key limits: sessions held, bytes stored, frames per second (``OMGS_KEY_MAX_*``; 0 = no limit).

A limit that is reached refuses new work only: a new session gets 429 ``key_session_limit`` or 403
``key_storage_limit``; a new frame of a key over its storage gets the error answer ``key_storage_limit`` (its seq
consumed, the frame not stored); frames over the key's rate are answered ``skipped/rate_limit`` in live mode and
read more slowly in upload mode (nothing dropped). Running sessions keep their streams, readers, finalize and delete
(deleting frees the storage).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from .errors import ApiError

_RATE_BURST_SECONDS = 0.5  # a key's token bucket holds half a second of frames


def tree_bytes(path: Path) -> int:
    """Bytes of the files under ``path`` (0 if it is gone); files that vanish while walking are skipped."""
    total = 0
    stack = [str(path)]
    while stack:
        try:
            with os.scandir(stack.pop()) as it:
                for e in it:
                    try:
                        if e.is_dir(follow_symlinks=False):
                            stack.append(e.path)
                        elif e.is_file(follow_symlinks=False):
                            total += e.stat(follow_symlinks=False).st_size
                    except OSError:
                        continue
        except OSError:
            continue
    return total


class KeyLimits:
    """The per-key limits of one server. Thread-safe; cheap on the hot path (storage sums cached ``cache_s``)."""

    def __init__(self, settings, sessions_of, cache_s: float = 1.0):
        self.settings = settings
        self._sessions_of = sessions_of  # owner -> list of its Session objects
        self._cache_s = cache_s
        self._used: dict[str, tuple[float, int]] = {}
        self._buckets: dict[str, list[float]] = {}  # owner -> [tokens, last refill time]
        self._lock = threading.Lock()

    # ------------------------------------------------------------------------------------------------ sessions

    def check_new_session(self, owner: str, held: int, storage: bool = True) -> None:
        """Raise the refusal for a new session of ``owner``, which holds ``held`` sessions now."""
        s = self.settings
        if s.key_max_sessions and held >= s.key_max_sessions:
            raise ApiError(429, "key_session_limit", f"this key holds {held} sessions, its limit "
                           f"(OMGS_KEY_MAX_SESSIONS={s.key_max_sessions}); delete one first",
                           headers={"Retry-After": "30"})
        if storage and self.over_storage(owner, fresh=True):
            raise ApiError(403, "key_storage_limit", self.storage_message(owner))

    # ------------------------------------------------------------------------------------------------ storage

    def storage_used(self, owner: str, fresh: bool = False) -> int:
        now = time.monotonic()
        hit = self._used.get(owner)
        if hit is not None and not fresh and now - hit[0] < self._cache_s:
            return hit[1]
        used = sum(tree_bytes(s.store.dir) for s in self._sessions_of(owner))
        self._used[owner] = (now, used)
        return used

    def over_storage(self, owner: str, fresh: bool = False) -> bool:
        limit = self.settings.key_max_bytes
        return bool(limit) and self.storage_used(owner, fresh) >= limit

    def storage_message(self, owner: str) -> str:
        return (f"this key's sessions store {self.storage_used(owner)} bytes, its limit (OMGS_KEY_MAX_BYTES="
                f"{self.settings.key_max_bytes}); delete a session to free space")

    def forget(self, owner: str) -> None:
        """Drop the cached storage sum (after a delete)."""
        self._used.pop(owner, None)

    # ------------------------------------------------------------------------------------------------ rate

    def take_frame(self, owner: str, now: float | None = None) -> float:
        """One frame of ``owner`` at ``now``: 0.0 when within its rate, else the seconds until a token is there (the
        token is taken either way in upload mode by waiting; live mode skips the frame and takes nothing)."""
        fps = self.settings.key_max_fps
        if not fps:
            return 0.0
        now = time.monotonic() if now is None else now
        burst = max(1.0, fps * _RATE_BURST_SECONDS)
        with self._lock:
            b = self._buckets.setdefault(owner, [burst, now])
            b[0] = min(burst, b[0] + (now - b[1]) * fps)
            b[1] = now
            if b[0] >= 1.0:
                b[0] -= 1.0
                return 0.0
            return (1.0 - b[0]) / fps

    def wait_frame(self, owner: str) -> float:
        """Upload mode: reserve the next token of ``owner``; the seconds to wait before reading on."""
        fps = self.settings.key_max_fps
        if not fps:
            return 0.0
        now = time.monotonic()
        burst = max(1.0, fps * _RATE_BURST_SECONDS)
        with self._lock:
            b = self._buckets.setdefault(owner, [burst, now])
            b[0] = min(burst, b[0] + (now - b[1]) * fps) - 1.0  # may go negative: the debt is the wait
            b[1] = now
            return max(0.0, -b[0] / fps)
