"""Bearer API keys. A session belongs to the key that created it (stored as a SHA-256 digest, never the key).

Keys come from ``OMGS_API_KEYS`` and from ``OMGS_API_KEYS_FILE`` (one a line); the file is re-read when its mtime
changes, so a key added or removed there takes effect without a restart (a removed key's open streams are closed
4401 at their next frame). Keys are compared in constant time and never logged: a ``?token=`` is cut from the
request's query string before the access log sees it."""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
import threading
import time
from pathlib import Path

from fastapi import Depends, Request, WebSocket
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import ApiError
from .tokens import new_token

log = logging.getLogger("omgs.server.auth")


def key_digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def read_keys_file(path: Path) -> list[str]:
    """The keys of a keys file: one a line, blank lines and ``#`` comments ignored."""
    out = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.append(line)
    return out


class KeyRing:
    """The accepted keys. ``owner(key)`` -> the digest that scopes sessions; None when the key is not accepted.

    With ``keys_file`` the file's keys are accepted too; its mtime is checked at most every ``recheck`` seconds and
    the file re-read when it changed. A file that is missing accepts none of its keys (revoking by deleting it); one
    that cannot be read keeps the last keys read (logged)."""

    def __init__(self, keys: list[str], disabled: bool = False, keys_file: Path | None = None,
                 recheck: float = 0.5):
        self.disabled = disabled
        self._fixed = [key_digest(k) for k in keys]
        self._file = Path(keys_file) if keys_file else None
        self._file_digests: list[str] = []
        self._mtime: int | None = None
        self._checked = -1e9
        self._recheck = recheck
        self._lock = threading.Lock()
        if self._file is not None:
            self._reload(force=True)

    @property
    def _digests(self) -> list[str]:
        return self._fixed + self._file_digests

    def _reload(self, force: bool = False) -> None:
        now = time.monotonic()
        if self._file is None or (not force and now - self._checked < self._recheck):
            return
        with self._lock:
            self._checked = now
            try:
                mtime = self._file.stat().st_mtime_ns
            except FileNotFoundError:
                if self._file_digests:
                    log.warning("keys file %s is gone: its keys are no longer accepted", self._file)
                self._file_digests, self._mtime = [], None
                return
            except OSError as exc:
                log.warning("keys file %s: %s (keeping the keys read before)", self._file, exc)
                return
            if mtime == self._mtime:
                return
            try:
                digests = [key_digest(k) for k in read_keys_file(self._file)]
            except (OSError, UnicodeDecodeError) as exc:
                log.warning("keys file %s unreadable: %s (keeping the keys read before)", self._file, exc)
                return
            self._file_digests, self._mtime = digests, mtime
            log.info("keys file %s read: %d key(s)", self._file, len(digests))  # counts only, never keys

    def owner(self, key: str | None) -> str | None:
        if self.disabled:
            return "anonymous"
        if not key:
            return None
        self._reload()
        d = key_digest(key)
        ok = None
        for known in self._digests:  # compare against every key, constant time each
            if hmac.compare_digest(known, d):
                ok = d
        return ok

    def empty(self) -> bool:
        return not self.disabled and not self._fixed and self._file is None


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


def websocket_key(ws: WebSocket) -> str | None:
    """The key a stream request carries (header, else ``?token=``); the token is cut from the scope's query string
    so that no access log line shows it."""
    key = _bearer(ws.headers.get("authorization")) or ws.query_params.get("token")
    qs = ws.scope.get("query_string") or b""
    if b"token=" in qs:
        from urllib.parse import parse_qsl, urlencode

        kept = [(k, v) for k, v in parse_qsl(qs.decode("latin-1"), keep_blank_values=True) if k != "token"]
        ws.scope["query_string"] = (urlencode(kept) + ("&" if kept else "") + "token=[redacted]").encode()
    return key


def websocket_owner(ws: WebSocket) -> str | None:
    ring: KeyRing = ws.app.state.keys
    return ring.owner(websocket_key(ws))
