"""``WS /v1/sessions/{id}/stream``: msgpack frames in, exactly one answer per frame seq out.

One connection per session at a time. The reader (this coroutine) parses and checks messages on the event loop (cheap
checks only); decoding and tracking run on the session's worker thread. Answers leave through one ordered outbox, so
they go out in seq order in both modes:

- ``upload``: each frame goes to the worker; the reader stops reading while ``upload_window`` frames are unanswered
  (backpressure), and paces reads to ``max_fps``.
- ``live``: one frame at a time in the engine; the newest waiting frame sits in a one-place slot, and a newer arrival
  answers the waiting one ``skipped/stale``; arrivals above ``max_fps`` (token bucket) are ``skipped/rate_limit``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

import msgpack
import numpy as np
from fastapi import WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse
from omgs_client import protocol as P
from omgs_engine.frame import DevicePose

from . import faults
from .auth import websocket_key
from .errors import error_body
from .session import Answer, Session, error_answer, pack, parse_frame

log = logging.getLogger("omgs.server.stream")

_RATE_BURST = 3.0  # live mode token bucket: frames allowed back to back
_LIMITED_WEIGHT = 0.3  # weight of a device pose while the device reports limited tracking
_ORTHO_TOL = 1e-2  # |R^T R - I| above this: not a rotation; below, float rounding (brought to SO(3))


def device_prior(msg: P.FrameMessage) -> DevicePose | None:
    """The frame's device pose prior as the engine takes it (None when the frame has none). A pose that fails the
    per-frame checks (NaN or infinite, not rigid, out of range, the device reporting no tracking) comes with weight 0
    and the reason, so the frame is still tracked and its answer says why its device pose was not used."""
    if msg.device_pose is None:
        return None
    T = np.asarray(msg.device_pose, np.float64).reshape(4, 4)
    reasons: list[str] = []
    weight = 1.0
    if not np.all(np.isfinite(T)):
        return DevicePose(np.eye(4), None, 0.0, "device_pose has NaN or infinite values")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-4):
        return DevicePose(np.eye(4), None, 0.0, f"device_pose is not a rigid transform: its last row is "
                          f"{[round(float(v), 4) for v in T[3]]}, not [0, 0, 0, 1]")
    R = T[:3, :3]
    det = float(np.linalg.det(R))
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if det <= 0 or err > _ORTHO_TOL:
        return DevicePose(np.eye(4), None, 0.0, f"device_pose is not rigid: its rotation block is not a rotation "
                          f"(det {det:.4g}, max |R^T R - I| {err:.3g}; scaled, sheared or mirrored)")
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ Vt  # float32 rounding from the device: the nearest rotation
    if float(np.linalg.norm(T[:3, 3])) > 1e4:
        return DevicePose(np.eye(4), None, 0.0, f"device_pose translation {float(np.linalg.norm(T[:3, 3])):.3g} m "
                          "is out of range (metres expected)")
    if msg.device_tracking_state == "not_available":
        return DevicePose(T, None, 0.0, "the device reports no tracking (device_tracking_state=not_available)")
    if msg.device_tracking_state == "limited":
        weight *= _LIMITED_WEIGHT
        reasons.append("the device reports limited tracking")
    c = msg.device_confidence
    if c is not None:
        if not (np.isfinite(c) and 0.0 <= c <= 1.0):
            return DevicePose(T, None, 0.0, f"device_confidence must be in [0, 1], got {c}")
        if c < 1.0:
            weight *= c
            reasons.append(f"device_confidence {c:.2f}")
    gravity = None
    if msg.gravity is not None:
        g = np.asarray(msg.gravity, np.float64)
        if np.all(np.isfinite(g)) and np.linalg.norm(g) > 1e-6:
            gravity = g / np.linalg.norm(g)
        else:
            reasons.append("gravity ignored (not finite or zero)")
    if weight <= 0:
        return DevicePose(T, gravity, 0.0, "; ".join(reasons) or "device pose has weight 0")
    return DevicePose(T, gravity, weight, "; ".join(reasons) or None)


#: close code of a stream whose client does not read its answers fast enough (outbox over ``max_outbox``, or one
#: answer unsendable for ``send_timeout`` s); every answer is stored, a reconnect gets them again
SLOW_CLIENT_CLOSE = 4429
_SEND_BLOCKED_S = 1.0  # a send to a client that reads returns at once (the socket buffers take it)


async def _deny(ws: WebSocket, status: int, code: str, message: str) -> None:
    """Refuse the handshake with an HTTP answer in the usual error shape (or a close code if unsupported)."""
    try:
        await ws.send_denial_response(JSONResponse(error_body(code, message), status_code=status))
    except RuntimeError:
        await ws.close(code=4000 + status, reason=code)


async def stream_endpoint(ws: WebSocket, session_id: str) -> None:
    app = ws.app
    key = websocket_key(ws)
    owner = app.state.keys.owner(key)
    if owner is None:
        return await _deny(ws, 401, "unauthorized", "missing or unknown API key: send 'Authorization: Bearer <key>' "
                           "or '?token=<key>' (omgs-client: --api-key KEY or OMGS_API_KEY)")
    sess = app.state.manager.lookup(owner, session_id)
    if sess is None:
        return await _deny(ws, 404, "session_not_found", "no such session")
    got = await asyncio.to_thread(sess.stream_lock.acquire, True, 5.0)
    if not got:
        return await _deny(ws, 409, "session_busy", "another stream is connected to this session")
    conn = None
    try:
        await ws.accept()
        sess.websocket = ws
        conn = _Connection(ws, sess, app.state.settings, app.state.metrics, app.state.keys, key,
                           app.state.manager.limits)
        await conn.run()
    finally:
        sess.websocket = None
        drain = conn.drain_task if conn is not None else None
        if drain is not None and not drain.done():  # cancelled: release once every frame handed over is answered
            drain.add_done_callback(lambda _: sess.stream_lock.release())
        else:
            sess.stream_lock.release()


class _Connection:
    def __init__(self, ws: WebSocket, sess: Session, settings, metrics, keys=None, key: str | None = None,
                 limits=None):
        self.ws, self.sess, self.settings, self.metrics = ws, sess, settings, metrics
        self.keys, self.key, self.limits = keys, key, limits
        self.loop = asyncio.get_running_loop()
        self.outbox: asyncio.Queue = asyncio.Queue()
        self.inflight: set[int] = set()
        self.window = asyncio.Semaphore(settings.upload_window)
        self.closed = False
        # live mode
        self.slot: tuple | None = None
        self.slot_event = asyncio.Event()
        self.ending = False
        self.tokens = _RATE_BURST
        self.last_token = time.monotonic()
        self.next_read = 0.0
        self.drain_task: asyncio.Task | None = None
        self.too_slow = asyncio.Event()  # set once the client is too slow: reading and sending stop
        self.too_slow_reason = ""
        self.send_started: float | None = None  # when the send in progress began (None: not sending)

    # ------------------------------------------------------------------------------------------------ sending

    def _queue(self, item: Any, seq: int | None = None, window: bool = False) -> None:
        """Queue an answer (an Answer, or a future of one) in order; past ``max_outbox`` waiting answers the client
        is too slow and the stream ends (the answer is still produced and stored)."""
        if seq is not None:
            self.inflight.add(seq)
        self.outbox.put_nowait((item, seq, window))
        # the client's fault only while a send is blocked (TCP backpressure): answers queued behind a frame the
        # engine is still tracking are the engine's delay, not the client's
        blocked = self.send_started is not None and time.monotonic() - self.send_started > _SEND_BLOCKED_S
        if item is not None and blocked and self.outbox.qsize() > self.settings.max_outbox:
            self._too_slow(f"client_too_slow: over {self.settings.max_outbox} answers wait to be sent")

    def _too_slow(self, reason: str) -> None:
        if not self.too_slow.is_set():
            log.warning("session %s: %s; closing the stream (%d)", self.sess.id, reason, SLOW_CLIENT_CLOSE)
            self.too_slow_reason = reason
            self.too_slow.set()
            self.metrics.slow_clients.inc()

    async def _send(self, data: bytes) -> None:
        """Send one answer unless the client is too slow: a send blocked (by TCP backpressure) past
        ``send_timeout``, or interrupted by the outbox bound, ends the sending for this connection."""
        send = asyncio.ensure_future(self.ws.send_bytes(data))
        stop = asyncio.ensure_future(self.too_slow.wait())
        self.send_started = time.monotonic()
        try:
            done, _ = await asyncio.wait({send, stop}, timeout=self.settings.send_timeout,
                                         return_when=asyncio.FIRST_COMPLETED)
        finally:
            self.send_started = None
            stop.cancel()
        if send not in done:
            send.cancel()
            self._too_slow(f"client_too_slow: an answer waited {self.settings.send_timeout:g} s to be sent")
            self.closed = True
        elif send.exception() is not None:
            self.closed = True

    def _queue_thread(self, fn, *args, seq: int | None = None) -> None:
        self._queue(asyncio.ensure_future(asyncio.to_thread(fn, *args)), seq)

    async def _sender(self) -> None:
        while True:
            item, seq, window = await self.outbox.get()
            if item is None:
                return
            try:
                ans: Answer = await item if asyncio.isfuture(item) else item
            except Exception as exc:  # storing the answer failed: say so, the frame is not acknowledged
                log.exception("session %s: answer for seq %s failed", self.sess.id, seq)
                ans = error_answer(seq, "internal_error", f"{type(exc).__name__}: {exc}")
            finally:
                if seq is not None:
                    self.inflight.discard(seq)
                if window:
                    self.window.release()
            if not self.closed and not self.too_slow.is_set():
                faults.point("before_send")
                await self._send(ans.data)
            self.metrics.answer(ans)

    # ------------------------------------------------------------------------------------------------ live mode

    async def _tracker(self) -> None:
        """live: give the engine the newest waiting frame, one at a time."""
        while True:
            if self.slot is None:
                if self.ending:
                    return
                self.slot_event.clear()  # no await between the check and the clear: no lost wake-up
                await self.slot_event.wait()
                continue
            seq, raw, received, msg = self.slot
            self.slot = None
            fut = self.loop.run_in_executor(self.sess._worker, self.sess.process, seq, raw, received, msg)
            self._queue(fut, seq)
            try:
                await asyncio.shield(fut)
            except Exception:
                pass

    def _live_frame(self, seq: int, raw: bytes, received: float, msg: P.FrameMessage) -> None:
        now = received
        self.tokens = min(_RATE_BURST, self.tokens + (now - self.last_token) * self.settings.max_fps)
        self.last_token = now
        if self.tokens < 1.0:
            self._queue_thread(self.sess.skip, seq, "rate_limit", received, seq=seq)
            return
        self.tokens -= 1.0
        if self.slot is not None:
            old = self.slot
            self._queue_thread(self.sess.skip, old[0], "stale", old[2], seq=old[0])
        self.slot = (seq, raw, received, msg)
        self.inflight.add(seq)
        self.slot_event.set()

    # ------------------------------------------------------------------------------------------------ reading

    async def run(self) -> None:
        s, sess = self.settings, self.sess
        hello = P.HelloMessage(session_id=sess.id, mode=sess.mode, window=s.upload_window,
                               next_seq=sess.last_answered + 1, max_fps=s.max_fps,
                               max_message_bytes=s.max_message_bytes)
        await self.ws.send_bytes(pack(hello))
        sender = asyncio.create_task(self._sender())
        tracker = asyncio.create_task(self._tracker()) if sess.mode == "live" else None
        self.metrics.streams.inc()
        ended = False
        reader = asyncio.ensure_future(self._read_loop())
        stop = asyncio.ensure_future(self.too_slow.wait())
        try:
            await asyncio.wait({reader, stop}, return_when=asyncio.FIRST_COMPLETED)
            if not reader.done():  # too slow: stop reading, answer what was read, close with the code
                reader.cancel()
            try:
                ended = await reader
            except (WebSocketDisconnect, asyncio.CancelledError):
                if not self.too_slow.is_set():
                    raise
        except WebSocketDisconnect:
            pass
        finally:
            stop.cancel()
            if not reader.done():
                reader.cancel()
            self.metrics.streams.dec()
            # shielded: even if this handler is cancelled, in-flight frames are answered before the lock goes
            self.drain_task = asyncio.ensure_future(self._drain(sender, tracker, ended))
            await asyncio.shield(self.drain_task)
        if self.too_slow.is_set():
            await self._close_slow()
            return
        if ended and not self.closed:
            await self.ws.send_bytes(pack(sess.done_message()))
            sess.submit(sess.checkpoint)
            await self.ws.close(code=1000)

    async def _outbox_room(self) -> None:
        """The outbox is over ``max_outbox``: stop reading (the client's messages wait in TCP) until half of it is
        sent. A sender blocked by the client meanwhile means the client is too slow (the stream ends); a sender
        waiting for the engine (a slow frame, answers queued behind it) only delays reading."""
        s = self.settings
        while self.outbox.qsize() > s.max_outbox // 2:
            if self.send_started is not None and time.monotonic() - self.send_started > _SEND_BLOCKED_S:
                self._too_slow(f"client_too_slow: over {s.max_outbox} answers wait to be sent")
                await self.too_slow.wait()  # the reader is cancelled
            await asyncio.sleep(0.05)

    async def _close_slow(self) -> None:
        """Close with :data:`SLOW_CLIENT_CLOSE`. A client that reads nothing keeps the socket's buffers full, so the
        close frame cannot be sent through ASGI (uvicorn waits for the buffer to drain); then it is written to
        uvicorn's transport directly (queued behind the answers already buffered) and the connection closed."""
        self.closed = True
        reason = self.too_slow_reason[:120]
        try:
            await asyncio.wait_for(self.ws.close(code=SLOW_CLIENT_CLOSE, reason=reason), 1.0)
            return
        except Exception:  # noqa: BLE001 - timed out (buffers full) or the socket is gone
            pass
        proto = getattr(getattr(self.ws, "_send", None), "__self__", None)  # uvicorn's protocol, when it is uvicorn
        conn, transport = getattr(proto, "conn", None), getattr(proto, "transport", None)
        if conn is None or transport is None or transport.is_closing() or getattr(proto, "close_sent", True):
            return
        try:
            conn.send_close(SLOW_CLIENT_CLOSE, reason)
            transport.write(b"".join(conn.data_to_send()))
            proto.close_sent = True
            if getattr(proto, "read_paused", False):  # keep reading (and dropping) what the client sends: closing
                proto.read_paused = False  # with unread input would reset the connection, losing the close frame
                transport.resume_reading()
            # uvicorn closes on the client's close frame; a peer that never reads is cut after this grace
            proto.close_timer = self.loop.call_later(4 * self.settings.send_timeout, transport.abort)
        except Exception:  # noqa: BLE001 - best effort: the stream is over either way
            log.debug("session %s: direct close failed", self.sess.id, exc_info=True)

    async def _drain(self, sender: asyncio.Task, tracker: asyncio.Task | None, ended: bool) -> None:
        sess = self.sess
        if tracker is not None:
            if not ended:  # a frame waiting in the slot was never acknowledged: drop it
                if self.slot is not None:
                    self.inflight.discard(self.slot[0])
                self.slot = None
            self.ending = True
            self.slot_event.set()
            await tracker
        self._queue(None)
        await sender  # every frame handed to the engine is answered (and stored)
        with sess._count_lock:  # a dropped live frame was never answered: its seq may come again
            sess.last_seen = sess.last_answered

    async def _read_loop(self) -> bool:
        """Read until ``end`` (True) or a disconnect (False)."""
        s, sess = self.settings, self.sess
        while True:
            if sess.deleted:
                await self.ws.close(code=1001, reason="session deleted")
                return False
            if self.outbox.qsize() > s.max_outbox:
                await self._outbox_room()
            msg = await self.ws.receive()
            if msg["type"] == "websocket.disconnect":
                self.closed = True
                return False
            received = time.monotonic()
            data = msg.get("bytes")
            if data is None:
                self._queue(error_answer(None, "bad_message", "send binary msgpack messages, not text"))
                continue
            try:
                obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
            except Exception as exc:
                self._queue(error_answer(None, "bad_message", f"not valid msgpack: {type(exc).__name__}: {exc}"))
                continue
            kind = obj.get("type") if isinstance(obj, dict) else None
            if kind == "end":
                return True
            if kind != "frame":
                self._queue(error_answer(None, "bad_message", f"expected a map with type 'frame' or 'end', got "
                                         f"{('type ' + repr(kind)) if isinstance(obj, dict) else type(obj).__name__}"))
                continue
            frame, seq, problem = parse_frame(obj)
            if seq is None:
                self._queue(error_answer(None, "bad_message", f"frame without a valid seq: {problem or 'seq'}"))
                continue
            if seq in sess.retry_seqs and seq not in self.inflight:  # answered storage_error: it may come again
                sess.retry_seqs.discard(seq)
            elif seq <= sess.last_seen:
                await self._repeat(seq)
                continue
            sess.last_seen = max(sess.last_seen, seq)
            if len(data) > s.max_message_bytes:
                self._queue_thread(sess.reject, seq, "message_too_large", f"message is {len(data)} bytes, the "
                                   f"limit is {s.max_message_bytes}", received, seq=seq)
                continue
            if frame is None:
                self._queue_thread(sess.reject, seq, "bad_message", problem, received, seq=seq)
                continue
            if self.keys is not None and self.keys.owner(self.key) != sess.owner:  # the key was revoked
                await self.ws.close(code=4401, reason="unauthorized: the API key was revoked")
                self.closed = True
                return False
            if self.limits is not None:
                if self.limits.settings.key_max_bytes and await asyncio.to_thread(self.limits.over_storage,
                                                                                  sess.owner):
                    self.metrics.limited.labels("storage").inc()
                    self._queue_thread(sess.reject, seq, "key_storage_limit",
                                       self.limits.storage_message(sess.owner), received, seq=seq)
                    continue
                if sess.mode == "live" and self.limits.take_frame(sess.owner, received) > 0:
                    self.metrics.limited.labels("fps").inc()
                    self._queue_thread(sess.skip, seq, "rate_limit", received, seq=seq)
                    continue
                if sess.mode == "upload":
                    wait = self.limits.wait_frame(sess.owner)
                    if wait > 0:
                        self.metrics.limited.labels("fps").inc()
                        await asyncio.sleep(wait)
            if sess.mode == "live":
                self._live_frame(seq, data, received, frame)
                continue
            # upload: bounded window, then pacing
            await self.window.acquire()
            fut = self.loop.run_in_executor(sess._worker, sess.process, seq, data, received, frame)
            self._queue(fut, seq, window=True)
            now = time.monotonic()
            self.next_read = max(self.next_read + 1.0 / s.max_fps, now - 1.0 / s.max_fps)
            if self.next_read > now:
                await asyncio.sleep(self.next_read - now)

    async def _repeat(self, seq: int) -> None:
        """A seq not above the highest seen: resend its stored answer, or say why not."""
        if seq in self.inflight:
            self._queue(error_answer(seq, "non_monotonic_seq", f"seq {seq} is still in flight; seqs must increase"))
            return
        stored = await asyncio.to_thread(self.sess.store.answer, seq)
        if stored is not None:
            self._queue(Answer(seq, "resent", stored.answer))
        else:
            self._queue(error_answer(seq, "non_monotonic_seq", f"seq {seq} is not above the highest seq seen "
                                     f"({self.sess.last_seen}) and was never answered"))
