"""REST routes of wire contract v1 (bodies and answers are the models of ``omgs_client.protocol``)."""

from __future__ import annotations

import asyncio
import base64
import os
import secrets
from typing import Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, PlainTextResponse, Response
from omgs_client import protocol as P
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.background import BackgroundTask

from omgs_engine.camera import Intrinsics

from .auth import require_owner
from .errors import ApiError
from .images import depth_png, png_bytes, unit_png
from .session import Session
from .store import StorageError

_E = {"model": P.ErrorResponse}
_COMMON = {401: _E, 404: _E, 409: _E, 422: _E}

router = APIRouter()
v1 = APIRouter(prefix="/v1", responses=_COMMON)


def _manager(request: Request):
    return request.app.state.manager


def _session(request: Request, session_id: str, owner: str = Depends(require_owner)) -> Session:
    return _manager(request).get(owner, session_id)


def _engine(sess: Session):
    if sess.state == "failed":
        raise ApiError(500, "session_failed", sess.error or "session failed")
    if sess.system is None or sess.state == "restoring":
        raise ApiError(409, "session_not_ready", f"session is {sess.state}; retry in a moment")
    return sess.system


def _pose(values: list[float]) -> np.ndarray:
    from omgs_engine.lie import is_valid_pose

    T = np.asarray(values, dtype=np.float64).reshape(4, 4)
    if not is_valid_pose(T):
        raise ApiError(422, "invalid_pose", "T_wc must be a 4x4 rigid (or similarity) transform, row-major, with "
                       "last row [0, 0, 0, 1]")
    return T


def _view_intrinsics(sess: Session, given: P.Intrinsics | None, width: int, height: int) -> Intrinsics:
    src = given or sess.intrinsics
    if src is None:
        raise ApiError(422, "intrinsics_required", "give 'intrinsics' (the session has none yet: no frame and none "
                       "at creation)")
    try:
        K = Intrinsics(src.fx, src.fy, src.cx, src.cy, src.width, src.height)
    except ValueError as exc:
        raise ApiError(422, "invalid_intrinsics", str(exc)) from None
    return K if (K.width, K.height) == (width, height) else K.scaled(width, height)


def _check_size(request: Request, width: int, height: int) -> None:
    s = request.app.state.settings
    if width > s.max_render_side or height > s.max_render_side or width * height > s.max_render_pixels:
        raise ApiError(422, "render_too_large", f"{width}x{height} is over the limit ({s.max_render_side} px a side, "
                       f"{s.max_render_pixels} pixels)")


def _check_text(request: Request, text: str | None) -> str | None:
    if text is None:
        return None
    limit = request.app.state.settings.max_query_chars
    if len(text) > limit:
        raise ApiError(422, "query_too_long", f"text is {len(text)} characters, the limit is {limit}")
    if not text.strip():
        raise ApiError(422, "invalid_request", "text is empty")
    return text


#: where the image-text model is configured: the server's, not a session's, since it names files on the server
TEXT_QUERY_SETUP = ("The image-text model is a server setting, the same for every session (a session cannot set "
                    "it): fetch the weights on the server with 'omgs weights fetch clip-vit-b16', then start "
                    "omgs-server with --engine-config FILE (or OMGS_ENGINE_CONFIG=FILE), FILE holding "
                    "'semantics: {encoder: clip, encoder_path: clip-vit-base-patch16}' (a path relative to the "
                    "weights folder: OMGS_WEIGHTS_DIR, default ~/.cache/omgs/weights); new sessions then answer "
                    "text queries")


async def _engine_call(fn, *args):
    """Run a blocking engine reader in a thread; map the engine's errors to API errors."""
    from omgs_engine.system import TextQueryUnavailable

    try:
        return await asyncio.to_thread(fn, *args)
    except TextQueryUnavailable as exc:
        raise ApiError(409, "text_queries_unavailable", f"{exc}. {TEXT_QUERY_SETUP}") from None
    except ValueError as exc:
        raise ApiError(422, "invalid_request", str(exc)) from None


# ---------------------------------------------------------------------------------------------------- service


@router.get("/healthz", response_model=P.Health, tags=["service"])
async def healthz(request: Request) -> P.Health:
    """Liveness (no auth)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("omgs")
    except PackageNotFoundError:
        v = "unknown"
    m = _manager(request)
    return P.Health(version=v, device=request.app.state.settings.device, sessions=m.count(), **m.storage_health())


@router.get("/metrics", response_class=Response, tags=["service"],  # Response: errors documented as JSON
            responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text exposition"}, 401: _E})
async def metrics(request: Request, owner: str = Depends(require_owner)) -> Response:
    """Prometheus text exposition."""
    data = await asyncio.to_thread(generate_latest, request.app.state.metrics.registry)
    return Response(data, media_type=CONTENT_TYPE_LATEST)


# ---------------------------------------------------------------------------------------------------- sessions


@v1.post("/sessions", status_code=201, response_model=P.SessionInfo, tags=["sessions"],
         responses={403: _E, 429: _E, 503: _E})
async def create_session(request: Request, body: P.SessionCreate,
                         owner: str = Depends(require_owner)) -> P.SessionInfo:
    sess = await asyncio.to_thread(_manager(request).create, owner, body)
    return await asyncio.to_thread(sess.info)


@v1.get("/sessions", response_model=P.SessionList, tags=["sessions"])
async def list_sessions(request: Request, owner: str = Depends(require_owner)) -> P.SessionList:
    sessions = _manager(request).owned(owner)
    return P.SessionList(sessions=await asyncio.to_thread(lambda: [s.info() for s in sessions]))


@v1.get("/sessions/{session_id}", response_model=P.SessionInfo, tags=["sessions"])
async def get_session(sess: Session = Depends(_session)) -> P.SessionInfo:
    return await asyncio.to_thread(sess.info)


@v1.delete("/sessions/{session_id}", status_code=204, tags=["sessions"])
async def delete_session(request: Request, sess: Session = Depends(_session)) -> Response:
    """Stop the session's engine and remove everything it stored."""
    ws = getattr(sess, "websocket", None)
    sess.deleted = True
    request.app.state.events.forget(sess.id)  # ends its /events streams
    if ws is not None:
        try:
            await ws.close(code=1001, reason="session deleted")
        except Exception:
            pass
    await asyncio.to_thread(_manager(request).delete, sess)
    return Response(status_code=204)


@v1.post("/sessions/{session_id}/finalize", response_model=P.SessionInfo, tags=["sessions"], responses={500: _E})
async def finalize(sess: Session = Depends(_session)) -> P.SessionInfo:
    """Drain the mapping queues and run the final refinement (blocks until done); the state becomes ``ready``."""
    if sess.state == "failed":
        raise ApiError(500, "session_failed", sess.error or "session failed")
    try:
        await asyncio.wrap_future(sess.submit(sess.finalize))
    except StorageError as exc:
        raise ApiError(503, "storage_error", f"finalize could not be stored ({exc}); the session is not "
                       "finalized: retry once the server's disk takes writes", headers={"Retry-After": "30"}) from None
    except Exception as exc:
        raise ApiError(500, "session_failed", f"finalize failed: {type(exc).__name__}: {exc}") from None
    return await asyncio.to_thread(sess.info)


# ---------------------------------------------------------------------------------------------------- readers


@v1.post("/sessions/{session_id}/render", tags=["map"], response_class=Response,
         responses={200: {"content": {"image/png": {}}, "description": "rgb: 8-bit RGB; depth: 16-bit grayscale, "
                          "millimetres, 0 = empty; features: 8-bit RGB PCA colouring; relevancy: 8-bit grayscale "
                          "round(255 r)"}, 409: _E})
async def render(request: Request, body: P.RenderRequest, sess: Session = Depends(_session)) -> Response:
    system = _engine(sess)
    T = _pose(body.T_wc)
    _check_size(request, body.width, body.height)
    K = _view_intrinsics(sess, body.intrinsics, body.width, body.height)
    text = _check_text(request, body.text)
    if body.output == "relevancy" and text is None:
        raise ApiError(422, "invalid_request", "output 'relevancy' needs a 'text'")
    img = await _engine_call(system.render, T, K, body.output, text)
    if body.output == "depth":
        data = await asyncio.to_thread(depth_png, img)
    elif body.output == "relevancy":
        data = await asyncio.to_thread(unit_png, img)
    else:
        data = await asyncio.to_thread(png_bytes, img)
    return Response(data, media_type="image/png")


@v1.post("/sessions/{session_id}/query", response_model=P.QueryResponse, tags=["map"])
async def query(request: Request, body: P.QueryRequest, sess: Session = Depends(_session)) -> P.QueryResponse:
    """A text query (needs an image-text model) or a point query (pixel of a view, scale level)."""
    system = _engine(sess)
    if (body.text is None) == (body.point is None):
        raise ApiError(422, "invalid_request", "give exactly one of 'text' and 'point'")
    T_view = K_view = None
    if body.view is not None:
        T_view = _pose(body.view.T_wc)
        _check_size(request, body.view.width, body.view.height)
        K_view = _view_intrinsics(sess, body.view.intrinsics, body.view.width, body.view.height)
    if body.text is not None:
        text = _check_text(request, body.text)
        res = await _engine_call(system.query_text, text, T_view, K_view)
    else:
        pt = body.point
        T = _pose(pt.T_wc)
        if K_view is None:
            if sess.intrinsics is None:
                raise ApiError(422, "intrinsics_required", "give a 'view' (the session has no intrinsics yet)")
            K_view = _view_intrinsics(sess, None, sess.intrinsics.width, sess.intrinsics.height)
        res = await _engine_call(system.query_point, T, K_view, pt.x, pt.y, pt.scale)

    def _vec(a):
        return None if a is None else [float(v) for v in np.asarray(a).reshape(-1)]

    out = P.QueryResponse(count=int(res.count), bbox_min=_vec(res.bbox_min), bbox_max=_vec(res.bbox_max),
                          centroid=_vec(res.centroid))
    if res.mask is not None:
        mask = np.asarray(res.mask, dtype=bool)
        out.mask_height, out.mask_width = int(mask.shape[0]), int(mask.shape[1])
        out.mask_pixels = int(mask.sum())
        if body.return_mask:
            png = await asyncio.to_thread(png_bytes, mask.astype(np.uint8) * 255)
            out.mask_png_base64 = base64.b64encode(png).decode("ascii")
    return out


@v1.get("/sessions/{session_id}/map", tags=["map"], response_class=Response,
        responses={200: {"content": {"application/octet-stream": {}}, "description": "binary 3DGS PLY (INRIA "
                         "layout + semantic feature fields)"}})
async def export_map(sess: Session = Depends(_session), format: Literal["ply"] = Query("ply")) -> Response:
    system = _engine(sess)
    exports = sess.store.dir / "exports"
    exports.mkdir(exist_ok=True)
    path = exports / f"map-{secrets.token_hex(8)}.ply"
    try:
        await _engine_call(system.export_ply, path)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return FileResponse(path, media_type="application/octet-stream", filename=f"{sess.id[:8]}.ply",
                        background=BackgroundTask(os.unlink, path))


@v1.get("/sessions/{session_id}/trajectory", tags=["map"], response_class=Response,
        responses={200: {"content": {"text/plain": {}}, "description": "TUM: timestamp tx ty tz qx qy qz qw"}})
async def trajectory(sess: Session = Depends(_session), format: Literal["tum"] = Query("tum")) -> PlainTextResponse:
    """One line per frame with a pose, with the latest keyframe corrections."""
    from omgs_engine.lie import pose_to_tum

    system = _engine(sess)
    traj = await asyncio.to_thread(system.trajectory)
    lines = []
    for _, ts, T in traj:
        v = pose_to_tum(np.asarray(T, dtype=np.float64))
        lines.append(f"{ts:.6f} " + " ".join(f"{x:.9g}" for x in v))
    return PlainTextResponse("\n".join(lines) + ("\n" if lines else ""))
