"""The frame stream: frames in, one answer per frame out, over the session's WebSocket (msgpack, wire contract v1).

    async with AsyncFrameStreamer(ws_url, api_key="k") as st:
        for f in source:
            await st.send(f.image, f.timestamp)        # waits while `window` frames are unanswered (flow control)
        done = await st.end()                          # every frame answered, then the server's `done`
    # or, without asyncio, FrameStreamer(...): the same methods, blocking, plus `stream(frames)` -> answers

Answers (:class:`Pose`, :class:`Skipped`, :class:`FrameError`) come through ``async for a in st`` (``for a in
st.answers()`` on the sync streamer) and / or an ``on_answer`` callback, each frame's exactly once.

Delivery. A frame stays *pending* from its send until its answer arrives. When the connection drops, the streamer
reconnects (exponential backoff with jitter), reads the server's hello, resends every pending frame in seq order, and goes on.
The server answers a re-sent seq it has already answered with the stored answer (protocol.py, "Seq rules"), so an
answer lost with the connection comes back; an answer for a seq that is no longer pending is dropped, so none is
delivered twice. A re-sent frame the server still holds from the dead connection (answered ``non_monotonic_seq``) is
sent again after a short wait instead of being taken as its answer.

Modules: :mod:`.answers` (what comes back, the counters), :mod:`.connection` (URL, opening, fatal close codes,
backoff), :mod:`.pending` (the resend bookkeeping), :mod:`.streamer` (:class:`AsyncFrameStreamer`), :mod:`.sync`
(:class:`FrameStreamer`).
"""

from .answers import Answer, FrameError, Pose, Skipped, StreamStats, to_answer
from .connection import FATAL_CLOSE, Backoff, close_error, open_connection, stream_url
from .pending import RESEND_MAX, RESEND_WAIT_S, PendingFrames
from .streamer import AsyncFrameStreamer
from .sync import FrameStreamer

__all__ = ["AsyncFrameStreamer", "FrameStreamer", "Answer", "Pose", "Skipped", "FrameError", "StreamStats",
           "to_answer", "stream_url", "Backoff", "open_connection", "close_error", "FATAL_CLOSE", "PendingFrames",
           "RESEND_WAIT_S", "RESEND_MAX"]
