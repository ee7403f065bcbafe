"""omgs-server: the mapping service over HTTP and WebSocket (wire contract v1, see ``omgs_client.protocol``).

``create_app(settings)`` builds the FastAPI app; ``omgs-server`` (:mod:`omgs_server.cli`) serves it with uvicorn.
"""

from .settings import ServerSettings

__all__ = ["ServerSettings", "create_app"]


def create_app(settings: ServerSettings | None = None):
    from .app import create_app as _create

    return _create(settings)
