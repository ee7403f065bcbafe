"""Routes for watching a session live: the events stream, the keyframes, the newest frame, and the viewer's files."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import RedirectResponse, Response, StreamingResponse
from omgs_client import events as E

from .errors import ApiError
from .events import STATUS_PERIOD_S, event_stream
from .routes import _COMMON, _engine, _session
from .session import Session

VIEWER_DIR = Path(__file__).resolve().parent / "viewer"

live = APIRouter(prefix="/v1", responses=_COMMON)
pages = APIRouter()


def _schema(model) -> dict:
    s = model.model_json_schema()
    s.pop("title", None)
    return {"title": model.__name__, **s}


_EVENTS_DOC = (
    "Server-sent events (`text/event-stream`) of the session, for viewers and dashboards. Each event is an "
    "`event:` line naming its kind (`pose`, `keyframe`, `status`) and one `data:` line of JSON (the schemas below, "
    "without `type`). `pose`: the newest tracked frame. `keyframe`: a frame became a keyframe. `status`: counts, "
    f"tracking fps and mapping lag, every {STATUS_PERIOD_S} s. Events are coalesced per subscriber so that a slow "
    "reader never slows tracking: only the newest `pose` and `status` wait to be sent, `keyframe` events queue up to "
    "64 (older ones are dropped and counted in `status.events_dropped`). A comment line comes at least every 15 s. "
    "Send the API key in the `Authorization` header (browsers: `fetch()` with a streaming body).")


@live.get("/sessions/{session_id}/events", tags=["live"], response_class=StreamingResponse, description=_EVENTS_DOC,
          responses={200: {"description": "an endless event stream (ends when the session is deleted)",
                           "content": {"text/event-stream": {"schema": {
                               "oneOf": [_schema(m) for m in E.EVENT_MODELS]}}}}})
async def events(request: Request, sess: Session = Depends(_session)) -> StreamingResponse:
    hub = request.app.state.events
    sub = hub.subscribe(sess)
    return StreamingResponse(event_stream(hub, sess, sub), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@live.get("/sessions/{session_id}/keyframes", response_model=E.KeyframeList, tags=["live"])
async def keyframes(sess: Session = Depends(_session)) -> E.KeyframeList:
    """The keyframes with their current poses (bundle adjustment moves them as mapping goes on)."""
    system = _engine(sess)

    def _list():
        out, K = [], None
        for kf in system.keyframes():
            T = np.asarray(kf.T_wc, dtype=np.float64)
            out.append(E.KeyframePose(id=int(kf.id), frame_index=int(kf.frame_index), timestamp=float(kf.timestamp),
                                      T_wc=[float(v) for v in T.reshape(-1)]))
            k = kf.intrinsics
            K = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}
        return E.KeyframeList(keyframes=out, intrinsics=K)

    return await asyncio.to_thread(_list)


def _image_type(data: bytes) -> str:
    if data[:3] == b"\xff\xd8\xff":
        return "image/jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    return "application/octet-stream"


@live.get("/sessions/{session_id}/frames/latest", tags=["live"], response_class=Response,
          responses={200: {"content": {"image/jpeg": {}, "image/png": {}},
                           "description": "the newest tracked frame's image exactly as it was sent; headers "
                           "`X-Omgs-Seq`, `X-Omgs-Timestamp` and `X-Omgs-T-Wc` (16 comma-separated floats, "
                           "row-major; absent while initializing)"}})
async def latest_frame(sess: Session = Depends(_session)) -> Response:
    """The newest tracked frame this server process has seen (none after a restart until a frame comes)."""
    latest = sess.latest_frame
    if latest is None:
        raise ApiError(409, "session_not_ready", "no frame tracked since the server started")
    seq, ts, image, T = latest
    headers = {"X-Omgs-Seq": str(seq), "X-Omgs-Timestamp": f"{ts:.6f}", "Cache-Control": "no-store"}
    if T is not None:
        headers["X-Omgs-T-Wc"] = ",".join(f"{v:.9g}" for v in T)
    return Response(bytes(image), media_type=_image_type(image), headers=headers)


@pages.get("/viewer", include_in_schema=False)
async def viewer_root() -> RedirectResponse:
    return RedirectResponse("/viewer/", status_code=307)


@pages.get("/", include_in_schema=False)
async def root() -> RedirectResponse:
    return RedirectResponse("/viewer/", status_code=307)


__all__ = ["VIEWER_DIR", "live", "pages"]
