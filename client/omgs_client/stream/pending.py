"""The frames sent and not yet answered: what a reconnect resends, and which answer is a frame's first.

A frame is pending from its send until its answer arrives; an answer for a seq that is no longer pending (the stored
answer to a re-sent frame, already delivered) is a duplicate. The server answers ``non_monotonic_seq`` to a re-sent
frame it still holds from a dead connection; such a frame is sent again after :data:`RESEND_WAIT_S`, at most
:data:`RESEND_MAX` times, after which the server's error stands as its answer.
"""

from __future__ import annotations

from collections.abc import Iterator

RESEND_WAIT_S = 0.25  # before re-sending a frame the server still held from a dead connection
RESEND_MAX = 120  # ~30 s of such retries, then the server's error stands as the frame's answer


class PendingFrames:
    """Packed frame messages by seq, in the (increasing) order they were sent."""

    def __init__(self) -> None:
        self._frames: dict[int, bytes] = {}
        self._resend_tries: dict[int, int] = {}
        self.last_seq: int | None = None  # the highest seq ever added

    def __len__(self) -> int:
        return len(self._frames)

    def __contains__(self, seq: int) -> bool:
        return seq in self._frames

    def seqs(self) -> list[int]:
        return list(self._frames)

    def packed(self) -> Iterator[bytes]:
        """The messages to resend, in seq order (a snapshot: safe while frames are answered meanwhile)."""
        return iter(list(self._frames.values()))

    def get(self, seq: int) -> bytes | None:
        return self._frames.get(seq)

    def check_next(self, seq: int) -> None:
        """A ValueError unless ``seq`` is above every seq sent so far."""
        if self.last_seq is not None and seq <= self.last_seq:
            raise ValueError(f"seq {seq} is not above the last seq sent ({self.last_seq})")

    def add(self, seq: int, packed: bytes) -> None:
        self.check_next(seq)
        self._frames[seq] = packed
        self.last_seq = seq

    def answer(self, seq: int) -> bool:
        """Take ``seq`` off the pending frames; False when it was not pending (a duplicate, or never ours)."""
        if seq not in self._frames:
            return False
        del self._frames[seq]
        self._resend_tries.pop(seq, None)
        return True

    def try_resend(self, seq: int, max_tries: int = RESEND_MAX) -> bool:
        """Count one more resend of a pending ``seq`` the server still holds; False when it is not pending or has
        had ``max_tries`` already (then the server's answer stands)."""
        tries = self._resend_tries.get(seq, 0)
        if seq not in self._frames or tries >= max_tries:
            return False
        self._resend_tries[seq] = tries + 1
        return True
