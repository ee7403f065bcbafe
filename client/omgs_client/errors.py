"""Typed exceptions for the server's error answers.

Every 4xx/5xx answer of the server carries ``{"detail": {"code": str, "message": str}}``; :func:`error_from_response`
turns it into the most specific :class:`OmgsError` subclass, chosen by the code first and the HTTP status second.
"""

from __future__ import annotations

from typing import Any


class OmgsError(Exception):
    """Base class of every error this client raises for a server answer.

    ``code`` is the server's machine-readable code (``"not_found"``, ...), ``message`` its human text and ``status``
    the HTTP status (``None`` for errors that arrive over the WebSocket or never reached the server).
    """

    def __init__(self, message: str, code: str = "error", status: int | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.status = status

    def __str__(self) -> str:
        where = f"HTTP {self.status}, " if self.status is not None else ""
        return f"{self.message} ({where}{self.code})"

    def __repr__(self) -> str:
        return f"{type(self).__name__}(code={self.code!r}, message={self.message!r}, status={self.status!r})"


class AuthError(OmgsError):
    """Missing, wrong or out-of-scope API key (401/403)."""


class NotFound(OmgsError):
    """The session (or the thing asked for in it) does not exist (404)."""


class BadRequest(OmgsError):
    """The server refused the request's content: bad body, bad intrinsics, bad render size... (400/413/422)."""


class Conflict(OmgsError):
    """The session is not in a state that allows the call (409), e.g. render before any keyframe."""


class SessionBusy(Conflict):
    """Another stream is already connected to the session (409 ``session_busy``)."""


class NotReady(Conflict):
    """The session cannot serve this yet: restoring, or no map yet (409 ``session_not_ready``)."""


class SessionFinalized(Conflict):
    """The session is finalized and takes no more frames (409 ``session_finalized``)."""


class TextQueriesUnavailable(OmgsError):
    """The server has no image-text model (the CPU default): text queries and relevancy renders are unavailable."""


class ServerBusy(OmgsError):
    """The server is at its session limit or otherwise unavailable (503)."""


class RateLimited(OmgsError):
    """Too many requests or frames (429)."""


class ServerError(OmgsError):
    """An internal error of the server (5xx other than 503)."""


class ConnectionFailed(OmgsError):
    """The server could not be reached (network error, refused connection, timeout)."""


class StreamError(OmgsError):
    """The frame stream failed for good (reconnects exhausted, or the server closed it with a fatal code)."""


# The codes of omgs_client.protocol.ERROR_CODES (and a few spellings other servers use).
_BY_CODE: dict[str, type[OmgsError]] = {
    "unauthorized": AuthError,
    "forbidden": AuthError,
    "session_not_found": NotFound,
    "not_found": NotFound,
    "too_many_sessions": ServerBusy,
    "invalid_request": BadRequest,
    "invalid_config": BadRequest,
    "invalid_intrinsics": BadRequest,
    "invalid_pose": BadRequest,
    "intrinsics_required": BadRequest,
    "render_too_large": BadRequest,
    "query_too_long": BadRequest,
    "text_queries_unavailable": TextQueriesUnavailable,
    "session_busy": SessionBusy,
    "session_not_ready": NotReady,
    "session_finalized": SessionFinalized,
    "session_failed": ServerError,
    "internal_error": ServerError,
    "rate_limited": RateLimited,
    "key_session_limit": RateLimited,
    "key_storage_limit": RateLimited,
    "client_too_slow": StreamError,
}

_BY_STATUS: dict[int, type[OmgsError]] = {
    400: BadRequest,
    401: AuthError,
    403: AuthError,
    404: NotFound,
    409: Conflict,
    413: BadRequest,
    422: BadRequest,
    429: RateLimited,
    503: ServerBusy,
}


def error_class(code: str | None, status: int | None) -> type[OmgsError]:
    """The exception class for a server ``code`` and HTTP ``status``."""
    if code:
        cls = _BY_CODE.get(code)
        if cls is None and ("text" in code or "language" in code or "clip" in code) and "unavailable" in code:
            cls = TextQueriesUnavailable
        if cls is not None:
            return cls
    if status is not None:
        if status in _BY_STATUS:
            return _BY_STATUS[status]
        if status >= 500:
            return ServerError
        if status >= 400:
            return BadRequest
    return OmgsError


def make_error(code: str | None, message: str, status: int | None = None) -> OmgsError:
    return error_class(code, status)(message, code=code or "error", status=status)


def parse_error_body(body: Any, status: int) -> tuple[str, str]:
    """``(code, message)`` from an error body: the contract's ``{"detail": {"code", "message"}}``, FastAPI's
    validation list ``{"detail": [{"msg": ...}, ...]}``, a bare ``{"detail": str}``, or anything else."""
    if isinstance(body, dict):
        detail = body.get("detail", body)
        if isinstance(detail, dict) and ("code" in detail or "message" in detail):
            return str(detail.get("code") or f"http_{status}"), str(detail.get("message") or "")
        if isinstance(detail, list):
            parts = []
            for item in detail:
                if isinstance(item, dict):
                    loc = ".".join(str(x) for x in item.get("loc", ()) if x != "body")
                    parts.append(f"{loc}: {item.get('msg', item)}" if loc else str(item.get("msg", item)))
                else:
                    parts.append(str(item))
            return "validation_error", "; ".join(parts)
        if isinstance(detail, str):
            return f"http_{status}", detail
    return f"http_{status}", str(body)[:500]


def error_from_response(status: int, body: Any) -> OmgsError:
    """The typed exception for an HTTP error answer (``body`` is the decoded JSON, or text when it was not JSON)."""
    code, message = parse_error_body(body, status)
    return make_error(code, message or f"HTTP {status}", status)
