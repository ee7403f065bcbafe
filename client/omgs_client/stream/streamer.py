"""The asynchronous frame streamer: flow control, answers, and recovery from a dropped connection.

Delivery. A frame stays *pending* from its send until its answer arrives. When the connection drops, the streamer
reconnects (exponential backoff with jitter), reads the server's hello, resends every pending frame in seq order,
and goes on. The server answers a re-sent seq it has already answered with the stored answer (protocol.py, "Seq
rules"), so an answer lost with the connection comes back; an answer for a seq that is no longer pending is dropped,
so none is delivered twice (see :mod:`.pending`).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from typing import Any, Literal

import numpy as np

from .. import protocol as wire
from ..encoding import encode_frame
from ..errors import ConnectionFailed, OmgsError, SessionBusy, StreamError
from .answers import Answer, StreamStats, to_answer
from .connection import FATAL_CLOSE, Backoff, close_error, open_connection
from .pending import RESEND_MAX, RESEND_WAIT_S, PendingFrames


class AsyncFrameStreamer:
    """Streams frames to one session and collects one answer per frame; reconnects and resends on a dropped link.

    ``window`` bounds the frames in flight (sent, not yet answered); :meth:`send` waits while it is full. The window
    in the server's hello lowers it further: that is the server's flow control in upload mode. ``image_format`` /
    ``jpeg_quality`` say how arrays are encoded; bytes are sent as they are (JPEG or PNG). ``start_seq`` is the
    first seq :meth:`send` uses; ``None`` takes the hello's ``next_seq`` (0 for a new session, the next one to send
    when resuming). :meth:`connect` retries for ``busy_timeout`` seconds while the server still holds an earlier
    connection of the session (``session_busy``); a reconnect retries ``max_retries`` times with exponential
    ``backoff`` before the stream fails with :class:`StreamError`: a ``(base, cap)`` pair in seconds or a
    :class:`~omgs_client.stream.connection.Backoff` (jittered; pass one with a seeded ``rng`` for reproducible
    delays).
    """

    def __init__(self, url: str, *, api_key: str | None = None, window: int = 32,
                 image_format: Literal["jpeg", "png"] = "jpeg", jpeg_quality: int = 90, start_seq: int | None = None,
                 reconnect: bool = True, max_retries: int = 12, backoff: Backoff | tuple[float, float] = (0.1, 3.0),
                 open_timeout: float = 10.0, hello_timeout: float = 10.0, ping_interval: float | None = 20.0,
                 ping_timeout: float | None = 60.0, busy_timeout: float = 10.0,
                 on_answer: Callable[[Answer], Any] | None = None,
                 on_reconnect: Callable[[int], Any] | None = None):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        if image_format not in ("jpeg", "png"):
            raise ValueError(f"image_format must be jpeg or png, got {image_format!r}")
        self.url = url
        self.api_key = api_key
        self.window = int(window)
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self.next_seq: int | None = None if start_seq is None else int(start_seq)
        self.reconnect = reconnect
        self.max_retries = max_retries
        self.backoff = Backoff.of(backoff)
        self.open_timeout = open_timeout
        self.hello_timeout = hello_timeout
        self.busy_timeout = busy_timeout
        self.ping_interval = ping_interval
        self.ping_timeout = ping_timeout
        self._callbacks: list[Callable[[Answer], Any]] = [on_answer] if on_answer else []
        self._finish_hooks: list[Callable[[], Any]] = []
        self._on_reconnect = on_reconnect
        self.stats = StreamStats()
        self.hello: wire.HelloMessage | None = None  # the latest connection's hello
        self.done: wire.DoneMessage | None = None
        self.stream_errors: list[wire.ErrorAnswer] = []  # errors without a seq (a message the server could not read)

        self._pending = PendingFrames()
        self._ws = None
        self._gen = 0  # bumped when a connection is adopted and when it is lost
        self._recv_task: asyncio.Task | None = None
        self._reconnect_task: asyncio.Task | None = None
        self._tasks: set[asyncio.Task] = set()
        self._connected: asyncio.Event | None = None
        self._cond: asyncio.Condition | None = None
        self._send_lock: asyncio.Lock | None = None
        self._answers: asyncio.Queue | None = None
        self._done_fut: asyncio.Future | None = None
        self._ended = False
        self._closing = False
        self._finished = False
        self._fatal: BaseException | None = None

    # ------------------------------------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> AsyncFrameStreamer:
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    def add_callback(self, fn: Callable[[Answer], Any]) -> None:
        """``fn(answer)`` for every answer (on the event loop: keep it short)."""
        self._callbacks.append(fn)

    def add_finish_hook(self, fn: Callable[[], Any]) -> None:
        """``fn()`` once when the stream is over: done, failed for good, or closed."""
        self._finish_hooks.append(fn)

    async def connect(self) -> None:
        """Open the WebSocket and read the hello. Raises the typed error when the server refuses (bad key:
        :class:`AuthError`, unknown session: :class:`NotFound`, ...) or cannot be reached
        (:class:`ConnectionFailed`). Connected already (``OmgsClient.stream`` connects, then ``with`` enters): a
        no-op, not a second connection that the server would refuse as ``session_busy``."""
        if self._ws is not None and not self._closing and self._connected is not None and self._connected.is_set():
            return
        if self._cond is None:
            self._cond = asyncio.Condition()
            self._send_lock = asyncio.Lock()
            self._connected = asyncio.Event()
            self._answers = asyncio.Queue()
            self._done_fut = asyncio.get_running_loop().create_future()
        deadline = asyncio.get_running_loop().time() + self.busy_timeout
        while True:
            try:
                ws, hello = await self._open()
                break
            except SessionBusy:  # the server has not yet noticed an earlier connection go (a quick resume)
                if asyncio.get_running_loop().time() > deadline:
                    raise
                await asyncio.sleep(0.2)
        if not await self._adopt(ws, hello):
            await self.wait_connected()

    async def close(self) -> None:
        """Close the connection without ending the stream: pending frames stay unanswered, the session lives on
        (a later streamer resumes from the hello's ``next_seq``)."""
        self._closing = True
        tasks = [t for t in (self._reconnect_task, self._recv_task, *self._tasks) if t is not None and not t.done()]
        for t in tasks:
            t.cancel()
        for t in tasks:
            try:
                await t
            except BaseException:
                pass
        if self._ws is not None:
            try:
                await asyncio.wait_for(self._ws.close(), 2.0)
            except Exception:
                pass
        self._finish()
        await self._notify()

    # ------------------------------------------------------------------------------------------------ sending

    @property
    def effective_window(self) -> int:
        return min(self.window, self.hello.window) if self.hello is not None and self.hello.window > 0 else self.window

    @property
    def pending_seqs(self) -> list[int]:
        return self._pending.seqs()

    @property
    def fatal_error(self) -> BaseException | None:
        return self._fatal

    def encode(self, image: np.ndarray | bytes) -> bytes:
        """Wire bytes of a frame (arrays encoded with this streamer's format and quality)."""
        return encode_frame(image, self.image_format, self.jpeg_quality)

    async def send(self, image: np.ndarray | bytes, timestamp: float | None = None, *, seq: int | None = None,
                   intrinsics: tuple[float, float, float, float] | None = None, device=None) -> int:
        """Send one frame (an RGB [H, W, 3] uint8 array, encoded off the event loop, or JPEG/PNG bytes); returns
        its seq. Waits while the window is full. ``timestamp`` defaults to the wall clock. ``device``: the device's
        pose of the frame, a :class:`~omgs_client.sources.DeviceSample` or a [4, 4] / 16-float camera-to-world."""
        data = await asyncio.to_thread(self.encode, image) if isinstance(image, np.ndarray) else self.encode(image)
        return await self.send_encoded(data, timestamp, seq=seq, intrinsics=intrinsics, device=device)

    async def send_encoded(self, data: bytes, timestamp: float | None = None, *, seq: int | None = None,
                           intrinsics: tuple[float, float, float, float] | None = None, device=None) -> int:
        """:meth:`send` for bytes that are already JPEG/PNG."""
        if device is None:
            dev_fields: dict = {}
        elif hasattr(device, "message_fields"):
            dev_fields = device.message_fields()
        else:
            dev_fields = {"device_pose": [float(v) for v in np.asarray(device, np.float64).reshape(-1)]}
        self._check_usable()
        if self._ended:
            raise StreamError("the stream was ended; no more frames can be sent", code="stream_ended")
        assert self._cond is not None
        async with self._cond:
            # flow control: at most `effective_window` frames unanswered
            await self._cond.wait_for(lambda: len(self._pending) < self.effective_window or self._fatal is not None
                                      or self._closing)
            self._check_usable()
            seq = (self.next_seq or 0) if seq is None else int(seq)
            self._pending.check_next(seq)
            msg = wire.FrameMessage(seq=seq, timestamp=float(time.time() if timestamp is None else timestamp),
                                    image=data, intrinsics=None if intrinsics is None else
                                    [float(v) for v in intrinsics], **dev_fields)
            packed = wire.encode(msg)
            limit = self.hello.max_message_bytes if self.hello is not None else None
            if limit and len(packed) > limit:
                raise ValueError(f"frame {seq} is {len(packed)} bytes, over the server's limit of {limit} "
                                 f"(lower the JPEG quality or the resolution)")
            self._pending.add(seq, packed)
            self.next_seq = seq + 1
            self.stats.sent += 1
        await self._transmit(packed)
        return seq

    async def end(self, timeout: float | None = None) -> wire.DoneMessage:
        """Say the stream is over, wait until every frame is answered and the server's ``done``; returns it."""
        await self.send_end()
        assert self._done_fut is not None
        try:
            return await asyncio.wait_for(asyncio.shield(self._done_fut), timeout)
        except asyncio.TimeoutError:
            raise StreamError(f"no 'done' from the server within {timeout} s ({len(self._pending)} frames unanswered)",
                              code="timeout") from None

    async def send_end(self) -> None:
        """Send ``end`` without waiting for ``done`` (re-sent after a reconnect until ``done`` arrives)."""
        self._check_usable()
        if not self._ended:
            self._ended = True
            await self._transmit(wire.encode(wire.EndMessage()))

    async def wait_answered(self, timeout: float | None = None) -> None:
        """Wait until no frame is pending."""
        assert self._cond is not None

        async def _wait():
            async with self._cond:
                await self._cond.wait_for(lambda: not self._pending or self._fatal is not None or self._closing)

        await asyncio.wait_for(_wait(), timeout)
        self._check_usable()

    async def wait_connected(self) -> None:
        """Wait until a connection is up (after a drop: until the reconnect has resent the pending frames)."""
        assert self._connected is not None
        while not self._connected.is_set():
            self._check_usable()
            waiters = {asyncio.ensure_future(self._connected.wait()), asyncio.ensure_future(self._fatal_or_closed())}
            try:
                await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for w in waiters:
                    w.cancel()
        self._check_usable()

    async def _transmit(self, packed: bytes) -> None:
        """Send on the current connection. The frame is already pending (``end`` already flagged), so when the
        link fails, now or before we got the send lock, the reconnect resends it: nothing more to do here."""
        assert self._send_lock is not None
        await self.wait_connected()
        gen, ws = self._gen, self._ws
        async with self._send_lock:
            if gen != self._gen:
                return
            try:
                await ws.send(packed)
            except Exception as e:  # ConnectionClosed, OSError...
                self._connection_lost(gen, e)

    async def _fatal_or_closed(self) -> None:
        assert self._cond is not None
        async with self._cond:
            await self._cond.wait_for(lambda: self._fatal is not None or self._closing)

    async def _notify(self) -> None:
        if self._cond is not None:
            async with self._cond:
                self._cond.notify_all()

    def _check_usable(self) -> None:
        if self._fatal is not None:
            raise self._fatal
        if self._closing:
            raise StreamError("the streamer is closed", code="closed")
        if self._cond is None:
            raise StreamError("call connect() (or use the streamer as a context manager) first", code="not_connected")

    # ------------------------------------------------------------------------------------------------ answers

    def __aiter__(self) -> AsyncIterator[Answer]:
        return self._iter_answers()

    async def stream(self, frames) -> AsyncIterator[Answer]:
        """Send ``frames`` (an iterable or async iterable of arrays, bytes, ``(image, timestamp)`` pairs or
        :class:`~omgs_client.sources.SourceFrame` s) from a task, end the stream after the last one, and yield the
        answers as they come, until ``done``."""

        async def _send_one(f):
            if hasattr(f, "image"):
                await self.send(f.image, getattr(f, "timestamp", None), device=getattr(f, "device", None))
            elif isinstance(f, tuple):
                await self.send(f[0], f[1])
            else:
                await self.send(f)

        async def _send_all():
            if hasattr(frames, "__aiter__"):
                async for f in frames:
                    await _send_one(f)
            else:
                for f in frames:
                    await _send_one(f)
            await self.send_end()

        sender = asyncio.ensure_future(_send_all())
        it = self._iter_answers().__aiter__()
        try:
            while True:
                nxt = asyncio.ensure_future(it.__anext__())
                await asyncio.wait({nxt, sender}, return_when=asyncio.FIRST_COMPLETED)
                if sender.done() and sender.exception() is not None and not nxt.done():
                    nxt.cancel()
                    raise sender.exception()
                try:
                    yield await nxt
                except StopAsyncIteration:
                    break
            await sender
        finally:
            if not sender.done():
                sender.cancel()

    async def _iter_answers(self) -> AsyncIterator[Answer]:
        assert self._answers is not None
        while True:
            item = await self._answers.get()
            if item is None:
                self._answers.put_nowait(None)  # keep the end marker for other iterators
                if self._fatal is not None:
                    raise self._fatal
                return
            yield item

    async def _handle(self, gen: int, obj: Any) -> None:
        try:
            msg = wire.parse_server_message(obj)
        except Exception:
            return  # not a v1 server message: ignored
        if isinstance(msg, (wire.PoseAnswer, wire.SkippedAnswer)) or (isinstance(msg, wire.ErrorAnswer)
                                                                       and msg.seq is not None):
            await self._on_answer(gen, msg)
        elif isinstance(msg, wire.ErrorAnswer):
            self.stream_errors.append(msg)
        elif isinstance(msg, wire.HelloMessage):
            self.hello = msg
            await self._notify()
        elif isinstance(msg, wire.DoneMessage):
            self.done = msg
            assert self._done_fut is not None
            if self._pending:
                missing = self._pending.seqs()
                self._set_fatal(StreamError(f"the server said done with {len(missing)} frames unanswered "
                                            f"(first seqs {missing[:5]})", code="frames_unanswered"))
            elif not self._done_fut.done():
                self._done_fut.set_result(msg)
                self._finish()

    async def _on_answer(self, gen: int, msg) -> None:
        assert self._cond is not None and self._answers is not None
        seq = int(msg.seq)
        if (isinstance(msg, wire.ErrorAnswer) and msg.code == "non_monotonic_seq"
                and self._pending.try_resend(seq, RESEND_MAX)):
            # we never send a seq twice on one connection nor out of order, so the server still holds this frame
            # from an earlier (dead) connection: ask again shortly
            self._spawn(self._resend_later(gen, seq))
            return
        answer = to_answer(msg)
        async with self._cond:
            if not self._pending.answer(seq):
                self.stats.duplicates_dropped += 1  # answered before (a re-sent frame), or never ours
                return
            self.stats.count(answer)
            self._cond.notify_all()
        self._answers.put_nowait(answer)
        for fn in self._callbacks:
            fn(answer)

    async def _resend_later(self, gen: int, seq: int) -> None:
        await asyncio.sleep(RESEND_WAIT_S)
        assert self._send_lock is not None
        async with self._send_lock:
            packed = self._pending.get(seq)
            if packed is None or gen != self._gen:
                return  # answered meanwhile, or the link is gone (the reconnect resends it)
            try:
                await self._ws.send(packed)
                self.stats.resent += 1
            except Exception as e:
                self._connection_lost(gen, e)

    def _spawn(self, coro) -> None:
        t = asyncio.ensure_future(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)

    # ------------------------------------------------------------------------------------------------ connection

    async def _open(self):
        """Connect and read the hello: ``(ws, HelloMessage)``; typed errors on refusal."""
        return await open_connection(self.url, api_key=self.api_key, open_timeout=self.open_timeout,
                                     hello_timeout=self.hello_timeout, ping_interval=self.ping_interval,
                                     ping_timeout=self.ping_timeout)

    async def _adopt(self, ws, hello: wire.HelloMessage) -> bool:
        """Make ``ws`` the current connection: start its reader, resend the pending frames (and ``end``), open the
        gate. False when the link failed again meanwhile."""
        assert self._send_lock is not None and self._connected is not None
        async with self._send_lock:
            self.hello = hello
            if self.next_seq is None:
                self.next_seq = hello.next_seq
            self._gen += 1
            gen = self._gen
            self._ws = ws
            self._recv_task = asyncio.ensure_future(self._reader(gen, ws))
            try:
                for packed in self._pending.packed():
                    await ws.send(packed)
                    self.stats.resent += 1
                if self._ended and self._done_fut is not None and not self._done_fut.done():
                    await ws.send(wire.encode(wire.EndMessage()))
            except Exception as e:
                self._connection_lost(gen, e)
                return False
            if gen != self._gen:  # the reader saw the link fail already
                return False
            self._connected.set()
        await self._notify()  # the window may have changed
        return True

    async def _reader(self, gen: int, ws) -> None:
        try:
            async for raw in ws:
                if isinstance(raw, str):
                    continue
                try:
                    obj = wire.decode(raw)
                except Exception:
                    continue
                await self._handle(gen, obj)
        except asyncio.CancelledError:
            raise
        except Exception as e:  # ConnectionClosedError and transport failures
            self._connection_lost(gen, e, ws.close_code, ws.close_reason)
            return
        self._connection_lost(gen, None, ws.close_code, ws.close_reason)

    def _connection_lost(self, gen: int, exc: BaseException | None, close_code: int | None = None,
                         close_reason: str | None = None) -> None:
        if gen != self._gen or self._closing or self._fatal is not None:
            return
        assert self._connected is not None and self._done_fut is not None
        self._gen += 1  # this connection is finished
        self._connected.clear()
        if self._done_fut.done():
            return  # the stream is complete; nothing to recover
        if close_code in FATAL_CLOSE:
            self._set_fatal(close_error(close_code, close_reason))
            return
        if not self.reconnect:
            why = exc or f"closed by the server, code {close_code}"
            self._set_fatal(StreamError(f"connection lost ({why}) and reconnect is off", code="connection_lost"))
            return
        if self._reconnect_task is None or self._reconnect_task.done():
            self._reconnect_task = asyncio.ensure_future(self._reconnect_loop())

    async def _reconnect_loop(self) -> None:
        delays = self.backoff.delays()
        last: BaseException | None = None
        for _ in range(self.max_retries):
            await asyncio.sleep(next(delays))
            try:
                ws, hello = await self._open()
            except (ConnectionFailed, StreamError, SessionBusy) as e:
                last = e  # network trouble, or the server has not yet seen the old connection go
                continue
            except OmgsError as e:
                if e.status is not None and e.status >= 500:
                    last = e
                    continue
                self._set_fatal(e)  # the server refused the key or the session: retrying cannot help
                return
            self.stats.reconnects += 1
            if not await self._adopt(ws, hello):
                last = StreamError("the link failed again while resending", code="connection_lost")
                continue
            if self._on_reconnect is not None:
                self._on_reconnect(self.stats.reconnects)
            return
        self._set_fatal(StreamError(f"connection lost; {self.max_retries} reconnect attempts failed: {last}",
                                    code="reconnect_failed"))

    def _set_fatal(self, exc: BaseException) -> None:
        if self._fatal is not None:
            return
        self._fatal = exc
        if self._done_fut is not None and not self._done_fut.done():
            self._done_fut.set_exception(exc)
            self._done_fut.exception()  # retrieved: no "never retrieved" warning
        self._finish()
        if self._cond is not None:
            self._spawn(self._notify())

    def _finish(self) -> None:
        if self._finished:
            return
        self._finished = True
        if self._answers is not None:
            self._answers.put_nowait(None)
        for fn in self._finish_hooks:
            fn()

    def _abort_connection(self) -> None:
        """Drop the TCP connection abruptly (no close handshake), as a network failure would. For tests."""
        if self._ws is not None:
            self._ws.transport.abort()
