"""The FastAPI app factory. Nothing touches the disk until the app starts (lifespan), so the OpenAPI document can be
built from a bare app."""

from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from omgs_client import protocol as P

from .auth import KeyRing, install_key_redaction, load_or_generate_key
from .errors import BodyLimit, install_error_handlers
from .events import EventHub, end_streams_on_exit_signals
from .metrics import Metrics
from .routes import router, v1
from .routes_live import VIEWER_DIR, live, pages
from .settings import ServerSettings, is_loopback
from .stream import stream_endpoint

log = logging.getLogger("omgs.server")


class StartupError(RuntimeError):
    """The server refuses to start (e.g. auth disabled on a non-loopback address)."""


def resolve_keys(settings: ServerSettings) -> tuple[KeyRing, str | None]:
    """The key ring, and the generated key when none was configured (to be printed)."""
    if settings.auth_disabled:
        if not is_loopback(settings.host):
            raise StartupError(f"refusing to start without auth on non-loopback address {settings.host!r}: set "
                               "OMGS_API_KEYS or bind to 127.0.0.1")
        return KeyRing([], disabled=True), None
    keys = settings.key_list()
    if keys or settings.api_keys_file is not None:
        return KeyRing(keys, keys_file=settings.api_keys_file), None
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    key, _ = load_or_generate_key(settings.data_dir)
    return KeyRing([key]), key


def create_app(settings: ServerSettings | None = None) -> FastAPI:
    settings = settings or ServerSettings()
    install_key_redaction()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        from .manager import SessionManager

        ring, generated = resolve_keys(settings)
        if generated:
            print(f"omgs-server: no OMGS_API_KEYS set; API key (kept in {settings.data_dir}/api_key): {generated}",
                  flush=True)
        app.state.keys = ring
        app.state.events.bind(asyncio.get_running_loop())
        end_streams_on_exit_signals(app.state.events)
        manager = SessionManager(settings)
        manager.on_answer = app.state.events.answer
        manager.open()
        app.state.manager = manager
        app.state.metrics.watch(manager)
        try:
            yield
        finally:
            manager.close()

    # FastAPIOffline: /docs and /redoc load Swagger UI and ReDoc from files packaged with fastapi-offline, not a CDN
    app = FastAPIOffline(static_url="/docs-assets", title="omgs mapping server", version=f"{P.PROTOCOL_VERSION}",
                  description="Open-vocabulary monocular Gaussian-splatting SLAM as a service (OpenMonoGS-SLAM). "
                  "Wire contract v1; the frame stream is the WebSocket `/v1/sessions/{session_id}/stream` (msgpack, "
                  "see omgs_client.protocol).", lifespan=lifespan)
    app.state.settings = settings
    app.state.metrics = Metrics()
    app.state.events = EventHub()
    install_error_handlers(app)
    app.include_router(router)
    app.include_router(v1)
    app.include_router(live)
    app.include_router(pages)
    app.mount("/viewer/", StaticFiles(directory=VIEWER_DIR, html=True), name="viewer")
    app.add_api_websocket_route("/v1/sessions/{session_id}/stream", stream_endpoint)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    return app
