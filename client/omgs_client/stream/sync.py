"""The blocking frame streamer: :class:`AsyncFrameStreamer` on an event loop in a background thread."""

from __future__ import annotations

import asyncio
import queue as _queue
import threading
from collections.abc import Iterable, Iterator

import numpy as np

from .. import protocol as wire
from ..errors import StreamError
from .answers import Answer, StreamStats
from .streamer import AsyncFrameStreamer


class FrameStreamer:
    """Blocking version of :class:`AsyncFrameStreamer` (same arguments), for scripts and notebooks.

    The WebSocket runs on an event loop in a background thread. :meth:`send` encodes in the calling thread and
    blocks while the window is full; answers come through :meth:`answers` (an iterator), :meth:`stream` (send an
    iterable, get the answers) and / or ``on_answer`` (called on the background thread: keep it short).
    """

    def __init__(self, url: str, **kwargs):
        self._queue: _queue.Queue = _queue.Queue()
        user_cb = kwargs.pop("on_answer", None)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="omgs-stream", daemon=True)
        self._thread.start()
        self._async = AsyncFrameStreamer(url, **kwargs)
        self._async.add_callback(self._queue.put)
        if user_cb is not None:
            self._async.add_callback(user_cb)
        self._async.add_finish_hook(lambda: self._queue.put(None))
        self._closed = False

    def _run(self, coro, timeout: float | None = None):
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return fut.result(timeout)
        except BaseException:
            fut.cancel()
            raise

    @property
    def stats(self) -> StreamStats:
        return self._async.stats

    @property
    def hello(self) -> wire.HelloMessage | None:
        return self._async.hello

    @property
    def next_seq(self) -> int | None:
        return self._async.next_seq

    @property
    def pending_seqs(self) -> list[int]:
        return self._async.pending_seqs

    @property
    def done(self) -> wire.DoneMessage | None:
        return self._async.done

    def __enter__(self) -> FrameStreamer:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def connect(self, timeout: float | None = None) -> None:
        try:
            self._run(self._async.connect(), timeout)
        except BaseException:
            self.close()
            raise

    def send(self, image: np.ndarray | bytes, timestamp: float | None = None, *, seq: int | None = None,
             intrinsics: tuple[float, float, float, float] | None = None, timeout: float | None = None,
             device=None) -> int:
        data = self._async.encode(image)
        return self._run(self._async.send_encoded(data, timestamp, seq=seq, intrinsics=intrinsics, device=device),
                         timeout)

    def end(self, timeout: float | None = None) -> wire.DoneMessage:
        return self._run(self._async.end(timeout))

    def send_end(self, timeout: float | None = None) -> None:
        """Send ``end``; the answers still to come and ``done`` arrive through :meth:`answers`."""
        self._run(self._async.send_end(), timeout)

    def wait_answered(self, timeout: float | None = None) -> None:
        self._run(self._async.wait_answered(timeout))

    def answers(self, timeout: float | None = None) -> Iterator[Answer]:
        """Answers in arrival order until the stream is over (done; failed: raised; or closed); ``timeout`` bounds
        each wait."""
        while True:
            try:
                item = self._queue.get(timeout=timeout)
            except _queue.Empty:
                raise StreamError(f"no answer within {timeout} s", code="timeout") from None
            if item is None:
                self._queue.put(None)
                if self._async.fatal_error is not None:
                    raise self._async.fatal_error
                return
            yield item

    def poll_answers(self) -> list[Answer]:
        """The answers that arrived since the last call, without waiting."""
        out = []
        while True:
            try:
                item = self._queue.get_nowait()
            except _queue.Empty:
                return out
            if item is None:
                self._queue.put(None)
                return out
            out.append(item)

    def stream(self, frames: Iterable, timeout: float | None = None) -> Iterator[Answer]:
        """Send ``frames`` from a background thread and yield the answers as they come; the stream is ended after
        the last frame and the iteration stops after the server's ``done`` (then in :attr:`done`). A frame is an
        RGB array, JPEG/PNG bytes, an ``(image, timestamp)`` pair or anything with ``.image`` and ``.timestamp``
        (a :class:`~omgs_client.sources.SourceFrame`)."""
        failure: list[BaseException] = []
        stop = threading.Event()

        def _send_all():
            try:
                for f in frames:
                    if stop.is_set():  # the consumer stopped iterating
                        return
                    if hasattr(f, "image"):
                        self.send(f.image, getattr(f, "timestamp", None))
                    elif isinstance(f, tuple):
                        self.send(f[0], f[1])
                    else:
                        self.send(f)
                self.send_end()
            except BaseException as e:  # surfaced in the consuming thread
                failure.append(e)
                self._queue.put(None)

        t = threading.Thread(target=_send_all, name="omgs-send", daemon=True)
        t.start()
        try:
            for a in self.answers(timeout):
                if failure:
                    break
                yield a
        finally:
            stop.set()
        t.join()
        if failure:
            raise failure[0]

    def abort_connection(self) -> None:
        """Drop the TCP connection abruptly, as a network failure would (tests and demos of the reconnect)."""
        self._loop.call_soon_threadsafe(self._async._abort_connection)

    def close(self) -> None:
        """Close the connection without ending the stream (see :meth:`AsyncFrameStreamer.close`)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._run(self._async.close(), 10.0)
        except Exception:
            pass
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)
            if not self._thread.is_alive():
                self._loop.close()
