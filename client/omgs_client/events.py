"""The live events of a session, ``GET /v1/sessions/{id}/events`` (server-sent events), as models and iterators.

The server sends three kinds of event, each a JSON object on one ``data:`` line after an ``event:`` line naming its
kind:

- ``pose``: the newest tracked frame (seq, timestamp, ``T_wc``, tracking status, keyframe flag);
- ``keyframe``: a frame became a keyframe (its seq, timestamp and ``T_wc`` at that time);
- ``status``: the session's counts, tracking fps and mapping lag, about twice a second.

Events are coalesced per subscriber so that a slow reader never slows tracking: ``pose`` and ``status`` keep only
the newest one (a reader that falls behind skips poses: fetch ``/trajectory`` for the whole path), ``keyframe``
events queue up to a bound and the oldest are dropped beyond it (``status.events_dropped`` counts them).

    from omgs_client import OmgsClient
    with OmgsClient(url, api_key=key) as c:
        for ev in c.events(session_id):           # blocks; ends when the server closes the stream
            if ev.type == "pose":
                print(ev.seq, ev.T_wc)

``iter_events`` / ``aiter_events`` take an ``httpx.Client`` / ``httpx.AsyncClient`` directly. The API key goes in
the ``Authorization`` header, never in the URL.
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator, Iterator
from typing import Annotated, Literal

import httpx
from pydantic import BaseModel, Field, TypeAdapter

from .protocol import PoseAnswer


class PoseEvent(PoseAnswer):
    """The newest tracked frame: the stream's pose answer as sent, the same fields."""


class KeyframeEvent(BaseModel):
    """A frame became a keyframe (its pose at that time; bundle adjustment may move it later: see ``/keyframes``)."""

    type: Literal["keyframe"] = "keyframe"
    seq: int
    timestamp: float
    T_wc: list[float] | None


class StatusEvent(BaseModel):
    """The session's state, about twice a second while someone listens."""

    type: Literal["status"] = "status"
    state: str
    frames_received: int
    frames_tracked: int
    frames_skipped: int
    frames_rejected: int
    keyframes: int
    gaussians: int
    tracking_status: str | None = Field(None, description="the last frame's tracking status")
    fps: float = Field(description="tracked frames per second over the last 2 s")
    mapping_lag: int = Field(description="keyframes waiting for the mapper (mapping + semantics queues)")
    queue_depths: dict[str, int] = Field(default_factory=dict)
    last_seq: int | None = Field(None, description="seq of the newest tracked frame")
    events_dropped: int = Field(0, description="keyframe events this subscriber missed (it read too slowly)")


Event = Annotated[PoseEvent | KeyframeEvent | StatusEvent, Field(discriminator="type")]
_adapter: TypeAdapter = TypeAdapter(Event)
EVENT_MODELS = (PoseEvent, KeyframeEvent, StatusEvent)


def parse_event(kind: str, data: str) -> PoseEvent | KeyframeEvent | StatusEvent | None:
    """One SSE event (its ``event:`` name and ``data:`` text) as a model; None for kinds this client does not know."""
    if kind not in ("pose", "keyframe", "status"):
        return None
    obj = json.loads(data)
    obj["type"] = kind
    return _adapter.validate_python(obj)


class _SSEParser:
    """The text/event-stream framing (WHATWG): lines, blank line ends an event, ``:`` lines are comments."""

    def __init__(self):
        self.kind, self.data = "message", []

    def feed(self, line: str):
        if line == "":
            if self.data:
                ev = parse_event(self.kind, "\n".join(self.data))
                self.kind, self.data = "message", []
                return ev
            self.kind = "message"
            return None
        if line.startswith(":"):
            return None
        field, _, value = line.partition(":")
        value = value.removeprefix(" ")
        if field == "event":
            self.kind = value
        elif field == "data":
            self.data.append(value)
        return None


def _request(session_id: str, api_key: str | None) -> tuple[str, dict[str, str]]:
    headers = {"Accept": "text/event-stream", "Cache-Control": "no-cache"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    return f"/v1/sessions/{session_id}/events", headers


def _raise_for(resp: httpx.Response, body: bytes) -> None:
    from .errors import error_from_response

    try:
        decoded = json.loads(body)
    except ValueError:
        decoded = body.decode(errors="replace")
    raise error_from_response(resp.status_code, decoded)


def _connection_failed(http, exc: httpx.TransportError):
    from .errors import ConnectionFailed

    if isinstance(exc, httpx.TimeoutException):
        return ConnectionFailed(f"events: no data from {http.base_url} in time ({exc})", code="timeout")
    return ConnectionFailed(f"events: cannot reach {http.base_url}: {exc}", code="connection_failed")


def iter_events(http: httpx.Client, session_id: str, api_key: str | None = None,
                read_timeout: float | None = 60.0) -> Iterator[PoseEvent | KeyframeEvent | StatusEvent]:
    """Events of a session until the server ends the stream (e.g. the session is deleted). ``http`` has the base
    URL; ``api_key`` goes in the Authorization header (leave it None when ``http`` already sends one). The server
    sends a comment at least every 15 s, so ``read_timeout`` only fires on a dead link."""
    path, headers = _request(session_id, api_key)
    timeout = httpx.Timeout(30.0, read=read_timeout)
    try:
        with http.stream("GET", path, headers=headers, timeout=timeout) as resp:
            if resp.status_code != 200:
                _raise_for(resp, resp.read())
            parser = _SSEParser()
            for line in resp.iter_lines():
                ev = parser.feed(line)
                if ev is not None:
                    yield ev
    except httpx.TransportError as exc:
        raise _connection_failed(http, exc) from exc


async def aiter_events(http: httpx.AsyncClient, session_id: str, api_key: str | None = None,
                       read_timeout: float | None = 60.0) -> AsyncIterator[PoseEvent | KeyframeEvent | StatusEvent]:
    """The asyncio twin of :func:`iter_events`."""
    path, headers = _request(session_id, api_key)
    timeout = httpx.Timeout(30.0, read=read_timeout)
    try:
        async with http.stream("GET", path, headers=headers, timeout=timeout) as resp:
            if resp.status_code != 200:
                _raise_for(resp, await resp.aread())
            parser = _SSEParser()
            async for line in resp.aiter_lines():
                ev = parser.feed(line)
                if ev is not None:
                    yield ev
    except httpx.TransportError as exc:
        raise _connection_failed(http, exc) from exc


class KeyframePose(BaseModel):
    """A keyframe as ``GET /v1/sessions/{id}/keyframes`` lists it (its pose now, after bundle adjustment)."""

    id: int
    frame_index: int
    timestamp: float
    T_wc: list[float] = Field(description="16 floats row-major")


class KeyframeList(BaseModel):
    keyframes: list[KeyframePose]
    intrinsics: dict[str, float] | None = Field(None, description="fx, fy, cx, cy, width, height of the keyframes")
