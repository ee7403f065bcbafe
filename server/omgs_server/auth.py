"""Bearer API keys. A session belongs to the key that created it (stored as a SHA-256 digest, never the key)."""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
from pathlib import Path

from fastapi import Depends, Request, WebSocket
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import ApiError
from .tokens import new_token


def key_digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


class KeyRing:
    """The accepted keys. ``owner(key)`` -> the digest that scopes sessions; None when the key is not accepted."""

    def __init__(self, keys: list[str], disabled: bool = False):
        self.disabled = disabled
        self._digests = [key_digest(k) for k in keys]

    def owner(self, key: str | None) -> str | None:
        if self.disabled:
            return "anonymous"
        if not key:
            return None
        d = key_digest(key)
        ok = None
        for known in self._digests:  # compare against every key, constant time each
            if hmac.compare_digest(known, d):
                ok = d
        return ok


_TOKEN_RE = re.compile(r"((?:[?&]token=)|(?:[Bb]earer\s+))[^&\s\"']+")


class RedactKeys(logging.Filter):
    """Keeps API keys out of the logs: a ``?token=KEY`` in a logged URL (uvicorn logs each WebSocket's path with its
    query) or a ``Bearer KEY`` becomes ``[redacted]``."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:  # noqa: BLE001 - a record that cannot format is left to logging's own handling
            return True
        if "token=" in msg or "earer" in msg:
            clean = _TOKEN_RE.sub(r"\1[redacted]", msg)
            if clean != msg:
                record.msg, record.args = clean, ()
        return True


def install_key_redaction() -> None:
    """Add :class:`RedactKeys` to the loggers that can see request URLs (once)."""
    for name in ("uvicorn.error", "uvicorn.access", "uvicorn", "omgs"):
        lg = logging.getLogger(name)
        if not any(isinstance(f, RedactKeys) for f in lg.filters):
            lg.addFilter(RedactKeys())


def load_or_generate_key(data_dir: Path) -> tuple[str, bool]:
    """The key kept in ``DATA_DIR/api_key`` (mode 0600), made on first start. Returns (key, newly_made)."""
    path = data_dir / "api_key"
    if path.is_file():
        key = path.read_text().strip()
        if key:
            return key, False
    key = new_token(32)
    tmp = path.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return key, True


def _bearer(value: str | None) -> str | None:
    if not value:
        return None
    scheme, _, token = value.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


_bearer_scheme = HTTPBearer(auto_error=False, description="an API key from OMGS_API_KEYS")


def require_owner(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer_scheme)) -> str:
    """FastAPI dependency: the caller's owner digest, or 401."""
    ring: KeyRing = request.app.state.keys
    owner = ring.owner(creds.credentials if creds is not None else None)
    if owner is None:
        raise ApiError(401, "unauthorized", "missing or unknown API key: send 'Authorization: Bearer <key>' "
                       "(omgs-client: --api-key KEY or OMGS_API_KEY)",
                       headers={"WWW-Authenticate": "Bearer"})
    return owner


def websocket_owner(ws: WebSocket) -> str | None:
    ring: KeyRing = ws.app.state.keys
    return ring.owner(_bearer(ws.headers.get("authorization")) or ws.query_params.get("token"))
