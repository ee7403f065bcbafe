"""The sessions of a server: create (limits, config validation), look up (scoped by key), delete, restore at start."""

from __future__ import annotations

import logging
import shutil
import threading
import time
from pathlib import Path

from omgs_client import protocol as P
from pydantic import ValidationError

from omgs_engine.config import OmgsConfig, load_config

from . import faults
from .errors import ApiError, validation_message
from .placement import make_placement
from .priority import LiveFirst
from .limits import KeyLimits
from .session import Session
from .settings import ServerSettings
from .store import DELETED_PREFIX, SESSION_ID_RE, SessionStore, StorageError, session_dir
from .tokens import new_token

log = logging.getLogger("omgs.server")


class SessionManager:
    def __init__(self, settings: ServerSettings):
        self.settings = settings
        self.live_first = LiveFirst(settings.live_first_wait_s)  # live frames before upload frames (priority.py)
        self.data_dir = Path(settings.data_dir).resolve()
        self.base_cfg = load_config(settings.engine_config) if settings.engine_config else OmgsConfig()
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self.on_answer = None  # called on a session's worker thread with (session id, Answer) after each pose
        self.placement = make_placement(settings)  # where engines run: this process or a Ray cluster
        self._creating: dict[str, str] = {}  # session id -> owner, while its creation runs
        self.limits = KeyLimits(settings, self.owned)

    # ------------------------------------------------------------------------------------------------ life

    def open(self) -> None:
        """Load every session found in the data directory; each restores on its own worker (state 'restoring')."""
        (self.data_dir / "sessions").mkdir(parents=True, exist_ok=True)
        for d in sorted((self.data_dir / "sessions").iterdir()):
            if d.name.startswith(DELETED_PREFIX):  # a delete that a crash interrupted: finish it
                shutil.rmtree(d, ignore_errors=True)
                continue
            if not (SESSION_ID_RE.match(d.name) and any((d / f).is_file() for f in ("meta.sqlite", "meta.json",
                                                                                   "stream.log"))):
                continue
            try:
                store = SessionStore(d, fsync=self.settings.fsync)
                meta = store.meta()
                if "owner" not in meta:
                    if store.counts()["last_seq"] < 0:  # creation never finished (nothing was ever answered)
                        store.remove()
                    else:  # answered frames but no owner (index and meta.json both lost): keep the data
                        store.close()
                        log.error("session folder %s has stored frames but no owner (meta.sqlite and meta.json "
                                  "lost); left as is", d)
                    continue
                cfg = session_config(self.base_cfg, meta.get("mode", "upload"), meta.get("config") or {})
                sess = Session(d.name, meta["owner"], store, self.settings, cfg, self.settings.device, meta,
                               on_answer=self.on_answer, placement=self.placement,
                               live_first=self.live_first)
                self._sessions[d.name] = sess
                sess.start(restore=True)
                log.info("session %s found: restoring (%d answers stored)", d.name, sum(sess.counts.values()))
            except Exception:
                log.exception("session folder %s could not be opened; left as is", d)

    def close(self) -> None:
        with self._lock:
            sessions = list(self._sessions.values())
            self._sessions.clear()
        for s in sessions:
            try:
                s.close()
            except Exception:
                log.exception("session %s: close failed", s.id)
        self.placement.close()

    # ------------------------------------------------------------------------------------------------ access

    def all(self) -> list[Session]:
        with self._lock:
            return [s for s in self._sessions.values() if s is not None]

    def count(self) -> int:
        return len(self.all())

    def lookup(self, owner: str, session_id: str) -> Session | None:
        with self._lock:
            s = self._sessions.get(session_id)
        return s if s is not None and s.owner == owner else None

    def get(self, owner: str, session_id: str) -> Session:
        s = self.lookup(owner, session_id)
        if s is None:
            raise ApiError(404, "session_not_found", f"no session {session_id[:80]!r} for this key")
        return s

    def owned(self, owner: str) -> list[Session]:
        return sorted((s for s in self.all() if s.owner == owner), key=lambda s: s.created_at)

    # ------------------------------------------------------------------------------------------------ changes

    def create(self, owner: str, body: P.SessionCreate) -> Session:
        """Blocking (run it in a thread): validates, makes the folder and the engine."""
        bad = _path_overrides(body.config or {}, self.base_cfg.model_dump())
        if bad:
            raise ApiError(422, "invalid_config", f"config: {', '.join(bad)} name files on the server and cannot be set "
                           "per session (set them in the server's OMGS_ENGINE_CONFIG)")
        try:
            cfg = session_config(self.base_cfg, body.mode, body.config or {})
        except ValidationError as exc:
            raise ApiError(422, "invalid_config", "config: " + validation_message(exc.errors(include_url=False)))
        except ValueError as exc:
            raise ApiError(422, "invalid_config", f"config: {exc}")
        self.placement.check(cfg, self.settings.device)  # fast: what the cluster can never (or not now) give
        sid = new_token(24)
        self.limits.check_new_session(owner, len(self.owned(owner)))
        with self._lock:  # the count again under the lock, creations in progress included
            held = sum(1 for k, s in self._sessions.items()
                       if (s.owner if s is not None else self._creating.get(k)) == owner)
            self.limits.check_new_session(owner, held, storage=False)
            if len(self._sessions) >= self.settings.max_sessions:
                raise ApiError(503, "too_many_sessions", f"the server holds {len(self._sessions)} sessions, its "
                               f"limit (OMGS_MAX_SESSIONS={self.settings.max_sessions}); delete one or retry later",
                               headers={"Retry-After": "30"})
            self._sessions[sid] = None  # type: ignore[assignment]  # reserve the place
            self._creating[sid] = owner
        store = None
        try:
            try:
                faults.check_write()
                store = SessionStore(session_dir(self.data_dir, sid), fsync=self.settings.fsync, create=True)
            except OSError as exc:
                shutil.rmtree(session_dir(self.data_dir, sid), ignore_errors=True)
                raise ApiError(503, "storage_error", f"the session could not be stored ({exc}): the server's data "
                               "directory takes no writes; retry later", headers={"Retry-After": "30"}) from None
            meta = {"name": body.name, "mode": body.mode, "created_at": time.time(),
                    "intrinsics": body.intrinsics.model_dump() if body.intrinsics else None,
                    "config": body.config or {}, "state": "active"}
            try:
                store.set_meta(**meta)
                store.set_meta(owner=owner)  # last: a folder without an owner is an unfinished creation
            except StorageError as exc:
                store.remove()
                raise ApiError(503, "storage_error", f"the session could not be stored ({exc}): the server's data "
                               "directory takes no writes; retry later", headers={"Retry-After": "30"}) from None
            sess = Session(sid, owner, store, self.settings, cfg, self.settings.device, meta,
                           on_answer=self.on_answer, placement=self.placement, live_first=self.live_first)
            sess.start(restore=False).result()
        except BaseException:
            with self._lock:
                self._sessions.pop(sid, None)
                self._creating.pop(sid, None)
            raise
        with self._lock:
            self._sessions[sid] = sess
            self._creating.pop(sid, None)
        if sess.state == "failed":
            self.delete(sess)
            raise ApiError(500, "session_failed", sess.error or "engine failed to start")
        return sess

    def storage_health(self) -> dict:
        """/healthz: the sessions whose storage refuses writes now, and the failed writes so far."""
        sessions = self.all()
        degraded = sum(1 for s in sessions if s.storage_error is not None)
        return {"status": "degraded" if degraded else "ok", "storage_degraded": degraded,
                "storage_errors": sum(s.storage_failures for s in sessions)}

    def delete(self, sess: Session) -> None:
        """Blocking: stop the engine and remove the session's folder."""
        with self._lock:
            self._sessions.pop(sess.id, None)
        sess.close(remove=True)
        self.limits.forget(sess.owner)


#: engine config keys that name files or folders on the server: never taken from a request
PATH_KEYS = frozenset({"weights_dir", "checkpoint", "retrieval_checkpoint", "sam_path", "encoder_path"})


# what a mode changes in the engine before the session's own overrides: a live session answers a phone, so the
# frame after a keyframe does not wait for that keyframe's bundle adjustment (it is applied when it is done), and a
# frame that makes a keyframe while the keyframe queue is full waits at most 0.5 s for room, not 5 s (a live stream
# skips the frames that arrive meanwhile, so waiting longer only freezes the answers; the queue may then pass
# system.keyframe_queue, counted as keyframe_overflows). Measured with scripts/load_test.py --matrix --matrix-live 2
# --seconds 30 (2 live + 2 upload sessions, 2 cores), one pair of runs: live p99 0.96-0.99 s instead of 2.7-5.3 s,
# 168 / 202 frames of 900 tracked instead of 93 / 117 (docs/reliability.md)
MODE_DEFAULTS: dict[str, dict] = {"live": {"tracking": {"classical": {"wait_for_ba": False}},
                                           "system": {"keyframe_queue_wait_s": 0.5}},
                                  "upload": {}}


def session_config(base: OmgsConfig, mode: str, overrides: dict) -> OmgsConfig:
    """The engine config of a session: the server's base, the mode's defaults, then the session's overrides."""
    return base.merged(MODE_DEFAULTS.get(mode, {})).merged(overrides)


def _path_overrides(over: dict, base: dict, prefix: str = "") -> list[str]:
    """Dotted names of path-valued keys that ``over`` would change (no request path reaches the filesystem)."""
    out = []
    for key, value in over.items():
        name = f"{prefix}{key}"
        here = base.get(key) if isinstance(base, dict) else None
        if isinstance(value, dict):
            out += _path_overrides(value, here if isinstance(here, dict) else {}, name + ".")
        elif key in PATH_KEYS and value != here:
            out.append(name)
    return out
