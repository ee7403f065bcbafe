"""Live session events for ``GET /v1/sessions/{id}/events`` (server-sent events).

The session's worker thread hands every answer to :meth:`EventHub.answer` right after storing it. That call never
waits: with nobody listening it returns at once, otherwise it passes the answer's bytes to the event loop
(``call_soon_threadsafe``) and returns; the loop builds the events. On the loop each subscriber keeps a coalescing mailbox: the newest ``pose`` and
the newest ``status`` replace older ones not yet sent, ``keyframe`` events queue up to :data:`MAX_KEYFRAME_EVENTS`
and the oldest are dropped beyond that (counted). A subscriber that reads slowly therefore holds a bounded amount of
memory, skips poses, and never slows the publisher or the other subscribers; its HTTP response waits on its own
socket only.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import threading
import time
from collections import deque
from typing import TYPE_CHECKING

import msgpack
from omgs_client.events import KeyframeEvent, PoseEvent, StatusEvent

if TYPE_CHECKING:
    from .session import Answer, Session

log = logging.getLogger("omgs.server.events")

MAX_KEYFRAME_EVENTS = 64  # per subscriber; a keyframe event is ~300 bytes
STATUS_PERIOD_S = 0.5
HEARTBEAT_S = 15.0  # an SSE comment at least this often, so proxies and clients see a live link
FPS_WINDOW_S = 2.0


class Subscriber:
    """One listener's mailbox (event-loop side only)."""

    def __init__(self):
        self.latest: dict[str, str] = {}  # pose / status: the newest wins
        self.keyframes: deque[str] = deque()
        self.dropped = 0
        self.wake = asyncio.Event()
        self.closed = False

    def offer(self, kind: str, data: str) -> None:
        if kind == "keyframe":
            if len(self.keyframes) >= MAX_KEYFRAME_EVENTS:
                self.keyframes.popleft()
                self.dropped += 1
            self.keyframes.append(data)
        else:
            self.latest[kind] = data
        self.wake.set()

    def take(self) -> list[tuple[str, str]]:
        """Everything waiting, oldest kind first: keyframes, then the pose, then the status."""
        out = [("keyframe", d) for d in self.keyframes]
        self.keyframes.clear()
        for kind in ("pose", "status"):
            if kind in self.latest:
                out.append((kind, self.latest.pop(kind)))
        self.wake.clear()
        return out


class _SessionFeed:
    """The subscribers of one session, its status ticker and its recent tracking times (for fps)."""

    def __init__(self):
        self.subs: set[Subscriber] = set()
        self.ticker: asyncio.Task | None = None
        self.tracked: deque[float] = deque()
        self.tracking_status: str | None = None
        self.last_seq: int | None = None


class EventHub:
    def __init__(self):
        self.loop: asyncio.AbstractEventLoop | None = None
        self._feeds: dict[str, _SessionFeed] = {}
        self._lock = threading.Lock()  # guards _feeds' membership and the per-feed tracking counters

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    # ------------------------------------------------------------------------------------------------ publishing

    def answer(self, session_id: str, ans: Answer) -> None:
        """Worker thread, after an answer is stored: note it, and pass it on if anyone listens. Never blocks."""
        if ans.kind != "pose":
            return
        now = time.monotonic()
        with self._lock:
            feed = self._feeds.get(session_id)
            if feed is None:
                feed = self._feeds[session_id] = _SessionFeed()
            feed.tracked.append(now)
            while feed.tracked and feed.tracked[0] < now - FPS_WINDOW_S:
                feed.tracked.popleft()
            listening = bool(feed.subs)
        if not listening or self.loop is None:
            return
        try:  # the tracking thread only hands the bytes over; the loop builds the events
            self.loop.call_soon_threadsafe(self._deliver, session_id, ans.data)
        except RuntimeError:  # the loop is closed (shutdown)
            pass

    def _deliver(self, session_id: str, data: bytes) -> None:
        """Event loop: the events of one pose answer, to every subscriber of the session."""
        feed = self._feeds.get(session_id)
        if feed is None or not feed.subs:
            return
        try:
            msg = msgpack.unpackb(data, raw=False)
            pose = PoseEvent.model_validate(msg)
        except Exception:
            log.exception("session %s: could not turn a pose answer into an event", session_id)
            return
        with self._lock:
            feed.tracking_status, feed.last_seq = pose.status, pose.seq
        events = []
        if pose.keyframe:
            events.append(("keyframe", KeyframeEvent(seq=pose.seq, timestamp=pose.timestamp,
                                                     T_wc=pose.T_wc).model_dump_json(exclude={"type"})))
        events.append(("pose", pose.model_dump_json(exclude={"type"})))
        for sub in list(feed.subs):
            for kind, data in events:
                sub.offer(kind, data)

    # ------------------------------------------------------------------------------------------------ listening

    def subscribe(self, sess: Session) -> Subscriber:
        """Event loop: a new subscriber of ``sess`` (starts the session's status ticker if it is the first)."""
        sub = Subscriber()
        with self._lock:
            feed = self._feeds.setdefault(sess.id, _SessionFeed())
            feed.subs.add(sub)
        if feed.ticker is None or feed.ticker.done():
            feed.ticker = asyncio.get_running_loop().create_task(self._tick(sess, feed))
        return sub

    def unsubscribe(self, session_id: str, sub: Subscriber) -> None:
        sub.closed = True
        with self._lock:
            feed = self._feeds.get(session_id)
            if feed is None:
                return
            feed.subs.discard(sub)
            idle = not feed.subs
        if idle and feed.ticker is not None:
            feed.ticker.cancel()
            feed.ticker = None

    def forget(self, session_id: str) -> None:
        """The session is gone: end its subscribers' streams."""
        with self._lock:
            feed = self._feeds.pop(session_id, None)
        if feed is None:
            return
        if feed.ticker is not None:
            feed.ticker.cancel()
        for sub in feed.subs:
            sub.closed = True
            sub.wake.set()

    def close_all(self) -> None:
        """End every subscriber's stream (any thread, signal handlers included)."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return

        def _close():
            for feed in list(self._feeds.values()):
                for sub in list(feed.subs):
                    sub.closed = True
                    sub.wake.set()

        try:
            loop.call_soon_threadsafe(_close)
        except RuntimeError:
            pass

    def status_event(self, sess: Session, sub: Subscriber | None = None) -> StatusEvent:
        """The session's status now (blocking: it reads the engine's status; run it in a thread)."""
        info = sess.info()
        now = time.monotonic()
        with self._lock:
            feed = self._feeds.get(sess.id)
            times = [t for t in feed.tracked if t >= now - FPS_WINDOW_S] if feed is not None else []
            track_status = feed.tracking_status if feed is not None else None
            last_seq = feed.last_seq if feed is not None else None
        # frames per second over the window: (n - 1) intervals between the first and the last tracked frame
        fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) >= 2 and times[-1] > times[0] else 0.0
        if track_status is None:
            track_status = (sess.engine_status() or {}).get("tracking_status")
        return StatusEvent(state=info.state, frames_received=info.frames_received, frames_tracked=info.frames_tracked,
                           frames_skipped=info.frames_skipped, frames_rejected=info.frames_rejected,
                           keyframes=info.keyframes, gaussians=info.gaussians, tracking_status=track_status,
                           fps=round(fps, 2), mapping_lag=sum(info.queue_depths.values()),
                           queue_depths=info.queue_depths, last_seq=last_seq,
                           events_dropped=sub.dropped if sub is not None else 0)

    async def _tick(self, sess: Session, feed: _SessionFeed) -> None:
        """A status event to every subscriber of ``sess`` each :data:`STATUS_PERIOD_S` while any is there."""
        try:
            while feed.subs:
                try:
                    st = await asyncio.to_thread(self.status_event, sess)
                except Exception:
                    log.exception("session %s: status event failed", sess.id)
                    st = None
                if st is not None:
                    for sub in list(feed.subs):
                        sub.offer("status", st.model_copy(update={"events_dropped": sub.dropped})
                                  .model_dump_json(exclude={"type"}))
                await asyncio.sleep(STATUS_PERIOD_S)
        except asyncio.CancelledError:
            pass


def end_streams_on_exit_signals(hub: EventHub) -> None:
    """uvicorn lets open responses finish before it shuts down, and an event stream never ends by itself: on SIGINT
    or SIGTERM end the streams first, then run the handler that was there (uvicorn's). Main thread only (where
    uvicorn installs its handlers); uvicorn puts the original handlers back when it stops."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGINT, signal.SIGTERM):
        prev = signal.getsignal(sig)
        if not callable(prev):
            continue

        def handler(signum, frame, prev=prev):
            hub.close_all()
            prev(signum, frame)

        signal.signal(sig, handler)


def sse(kind: str, data: str) -> bytes:
    """One server-sent event (``data`` is one line of JSON)."""
    return f"event: {kind}\ndata: {data}\n\n".encode()


async def event_stream(hub: EventHub, sess: Session, sub: Subscriber):
    """The body of one ``/events`` response: a retry hint, then the events as they come, comments as heartbeats."""
    try:
        yield b"retry: 2000\n: omgs events\n\n"
        while not sub.closed and not sess.deleted:
            try:
                await asyncio.wait_for(sub.wake.wait(), HEARTBEAT_S)
            except asyncio.TimeoutError:
                yield b": keep-alive\n\n"
                continue
            for kind, data in sub.take():
                yield sse(kind, data)
    finally:
        hub.unsubscribe(sess.id, sub)
