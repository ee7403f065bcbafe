"""The WebSocket side of a stream: its URL, opening it and reading the hello (typed errors on refusal), which close
codes end a stream for good, and the jittered backoff between reconnect attempts."""

from __future__ import annotations

import asyncio
import json
import random
from collections.abc import Iterator
from urllib.parse import urlsplit, urlunsplit

from .. import protocol as wire
from ..errors import ConnectionFailed, OmgsError, SessionBusy, StreamError, error_class, make_error, parse_error_body


def stream_url(server: str, session_id: str) -> str:
    """``ws(s)://host/v1/sessions/{id}/stream`` for an ``http(s)://host[/prefix]`` server URL."""
    parts = urlsplit(server if "://" in server else f"http://{server}")
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None:
        raise ValueError(f"server URL must be http(s):// or ws(s)://, got {server!r}")
    path = parts.path.rstrip("/") + f"/v1/sessions/{session_id}/stream"
    return urlunsplit((scheme, parts.netloc, path, "", ""))


# WebSocket close codes after which reconnecting is pointless: (error code, HTTP-like status).
FATAL_CLOSE = {1002: ("protocol_error", None), 1003: ("bad_message", None), 1007: ("bad_message", None),
               1008: ("unauthorized", 401), 1009: ("message_too_large", 413),
               4400: ("invalid_request", 400), 4401: ("unauthorized", 401), 4403: ("unauthorized", 403),
               4404: ("session_not_found", 404), 4413: ("message_too_large", 413), 4422: ("invalid_request", 422),
               # the client read its answers too slowly: reconnecting at once would only repeat it
               4429: ("client_too_slow", 429)}


def close_error(code: int, reason: str | None) -> OmgsError:
    """The typed error for a close code in :data:`FATAL_CLOSE`."""
    name, status = FATAL_CLOSE[code]
    return error_class(name, status)(reason or f"the server closed the stream (WebSocket code {code})",
                                     code=name, status=status)


class Backoff:
    """Delays between reconnect attempts: exponential backoff with jitter.

    The n-th delay of an episode is drawn uniformly from ``[d_n / 2, d_n]`` where ``d_n = min(cap, base * 2**n)``
    (jitter on half of each step, "equal jitter"), so every delay lies in ``[base / 2, cap]`` and clients that lost
    the same server at the same moment do not come back at the same instants. Half of each step stays fixed so
    that the retry window keeps at least half its unjittered length: with the defaults (0.1 s, 3 s, 12 attempts)
    it is 12-24 s, where full jitter (``[0, d_n]``) leaves under 7 s for 1% of clients and decorrelated jitter
    under 3.2 s (a server restart can take longer). ``rng`` (a :class:`random.Random`, or a seed) makes the delays
    reproducible, for tests.
    """

    def __init__(self, base: float, cap: float, rng: random.Random | int | None = None):
        if not 0 < base <= cap:
            raise ValueError(f"backoff needs 0 < base <= cap, got base={base}, cap={cap}")
        self.base = float(base)
        self.cap = float(cap)
        self.rng = rng if isinstance(rng, random.Random) else random.Random(rng)

    @classmethod
    def of(cls, spec: Backoff | tuple[float, float]) -> Backoff:
        """A :class:`Backoff` from itself or a ``(base, cap)`` pair (seconds)."""
        return spec if isinstance(spec, Backoff) else cls(*spec)

    def delays(self) -> Iterator[float]:
        """The delays of one reconnect episode (endless: the caller bounds the attempts)."""
        step = self.base
        while True:
            yield self.rng.uniform(step / 2, step)
            step = min(self.cap, step * 2)

    def __repr__(self) -> str:
        return f"Backoff(base={self.base}, cap={self.cap})"


async def open_connection(url: str, *, api_key: str | None, open_timeout: float, hello_timeout: float,
                          ping_interval: float | None, ping_timeout: float | None):
    """Connect and read the hello: ``(ws, HelloMessage)``; typed errors on refusal."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidHandshake, InvalidStatus

    headers = {"Authorization": f"Bearer {api_key}"} if api_key else None
    try:
        ws = await connect(url, additional_headers=headers, open_timeout=open_timeout,
                           ping_interval=ping_interval, ping_timeout=ping_timeout,
                           max_size=None, compression=None, proxy=None)
    except InvalidStatus as e:
        status = e.response.status_code
        try:
            code, message = parse_error_body(json.loads(e.response.body or b"{}"), status)
        except Exception:
            code, message = f"http_{status}", ""
        raise make_error(code, message or f"the server refused the WebSocket (HTTP {status})", status) from None
    except InvalidHandshake as e:
        raise StreamError(f"WebSocket handshake with {url} failed: {e}", code="handshake_failed") from None
    except (OSError, asyncio.TimeoutError) as e:
        raise ConnectionFailed(f"cannot connect to {url}: {e or type(e).__name__}",
                               code="connection_failed") from None
    try:
        raw = await asyncio.wait_for(ws.recv(), hello_timeout)
    except Exception as e:
        code, reason = ws.close_code, ws.close_reason
        await ws.close()
        if code in FATAL_CLOSE:
            raise close_error(code, reason) from None
        if code == 4409:
            raise SessionBusy(reason or "another stream is connected to this session", code="session_busy",
                              status=409) from None
        raise ConnectionFailed(f"no hello from {url}: {e or type(e).__name__}",
                               code="connection_failed") from None
    try:
        hello = wire.parse_server_message(wire.decode(raw))
    except Exception:
        await ws.close()
        raise StreamError("the server's first message is not a v1 hello", code="bad_message") from None
    if isinstance(hello, wire.ErrorAnswer):
        await ws.close()
        raise make_error(hello.code, hello.message)
    if not isinstance(hello, wire.HelloMessage):
        await ws.close()
        raise StreamError(f"expected a hello, got {hello.type!r}", code="bad_message")
    return ws, hello
