"""A tiny in-test WebSocket server on loopback that follows the stream part of wire contract v1 (protocol.py): hello
first, one answer per seq, stored answers for re-sent seqs, ``non_monotonic_seq`` for the rest, ``done`` after
``end``; upload-mode window. It can drop a connection on purpose, to test the client's reconnect."""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass, field

from omgs_client import protocol as wire


@dataclass
class FakeSession:
    window: int = 4
    delay_s: float = 0.0  # "tracking" time per frame
    answers: dict[int, bytes] = field(default_factory=dict)  # seq -> packed stored answer
    highest_seen: int = -1
    processed: list[int] = field(default_factory=list)  # seqs processed (each must appear once)
    sent_answers: list[int] = field(default_factory=list)  # every answer transmission (re-sends included)
    max_in_flight: int = 0
    connections: int = 0
    drop_after_received: set[int] = field(default_factory=set)  # abort the link when this total is reached
    received_total: int = 0
    reject_seq: set[int] = field(default_factory=set)  # answer these with a frame error
    close_code: int | None = None  # close every connection at once with this code (auth tests)
    http_refusal: tuple[int, bytes] | None = None  # refuse the handshake with this status and body

    @property
    def next_seq(self) -> int:
        return max(self.answers, default=-1) + 1


class FakeStreamServer:
    """``with FakeStreamServer() as srv: srv.url('abc')`` -> ws URL of session ``abc`` (created on first use)."""

    def __init__(self, **session_kwargs):
        self.session_kwargs = session_kwargs
        self.sessions: dict[str, FakeSession] = {}
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.port: int | None = None
        self._server = None
        self.active: set = set()

    def session(self, sid: str) -> FakeSession:
        if sid not in self.sessions:
            self.sessions[sid] = FakeSession(**self.session_kwargs)
        return self.sessions[sid]

    def url(self, sid: str) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/sessions/{sid}/stream"

    def __enter__(self) -> FakeStreamServer:
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(10)
        return self

    def __exit__(self, *exc) -> None:
        asyncio.run_coroutine_threadsafe(self._stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)

    async def _start(self) -> None:
        from websockets.asyncio.server import serve

        self._server = await serve(self._handler, "127.0.0.1", 0, process_request=self._process_request,
                                   max_size=None, compression=None)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _stop(self) -> None:
        self._server.close()
        await self._server.wait_closed()

    def _process_request(self, connection, request):
        sid = request.path.split("/")[3]
        s = self.session(sid)
        if s.http_refusal is not None:
            status, body = s.http_refusal
            resp = connection.respond(status, body.decode())
            resp.headers["Content-Type"] = "application/json"
            return resp
        return None

    async def _handler(self, ws) -> None:
        sid = ws.request.path.split("/")[3]
        s = self.session(sid)
        s.connections += 1
        if s.close_code is not None:
            await ws.close(s.close_code, "go away")
            return
        hello = wire.HelloMessage(session_id=sid, mode="upload", window=s.window, next_seq=s.next_seq, max_fps=1000.0,
                                  max_message_bytes=8 * 2**20)
        await ws.send(wire.encode(hello))
        inbox: asyncio.Queue = asyncio.Queue()
        in_flight: list[int] = []

        async def worker():
            while True:
                obj = await inbox.get()
                if obj is None:
                    return
                if obj.get("type") == "end":
                    d = wire.DoneMessage(frames_received=len(s.answers), frames_tracked=len(s.processed),
                                         frames_skipped=0, frames_rejected=0, keyframes=1, gaussians=0,
                                         next_seq=s.next_seq)
                    await ws.send(wire.encode(d))
                    await ws.close(1000)
                    return
                seq = obj["seq"]
                if seq not in s.answers:
                    await asyncio.sleep(s.delay_s)
                    if seq in s.reject_seq:
                        ans = wire.ErrorAnswer(seq=seq, code="corrupt_image", message="not a JPEG")
                    else:
                        T = [1.0, 0, 0, 0.01 * seq, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
                        ans = wire.PoseAnswer(seq=seq, timestamp=obj["timestamp"], T_wc=None if seq == 0 else T,
                                              status="initializing" if seq == 0 else "tracking",
                                              keyframe=seq % 5 == 0)
                    s.answers[seq] = wire.encode(ans)
                    s.processed.append(seq)
                in_flight.remove(seq)
                await ws.send(s.answers[seq])
                s.sent_answers.append(seq)

        task = asyncio.ensure_future(worker())
        try:
            async for raw in ws:
                obj = wire.decode(raw)
                if obj.get("type") == "frame":
                    seq = obj["seq"]
                    s.received_total += 1
                    if seq not in s.answers and (seq <= s.highest_seen or seq in in_flight):
                        err = wire.ErrorAnswer(seq=seq, code="non_monotonic_seq", message="seq not increasing")
                        await ws.send(wire.encode(err))
                        continue
                    s.highest_seen = max(s.highest_seen, seq)
                    in_flight.append(seq)
                    s.max_in_flight = max(s.max_in_flight, len(in_flight))
                    if s.received_total in s.drop_after_received:
                        ws.transport.abort()  # the link dies with frames in flight, answers not sent
                        break
                await inbox.put(obj)
        except Exception:
            pass
        finally:
            # a dead connection's unanswered frames are forgotten: never processed, so they may be sent again
            if in_flight:
                s.highest_seen = max(s.answers, default=-1)
            await inbox.put(None)
            task.cancel()
