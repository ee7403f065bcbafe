"""A mapping session: one SlamSystem, its on-disk store, and the single worker thread that feeds it.

Every engine call that changes the session (restore, push, checkpoint, finish, close) and every durable write of a
frame runs on the session's own worker thread, one at a time, in submission order; the event loop never blocks on
them. Readers (render, query, export, trajectory) run on the default thread pool against the engine's snapshots.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from omgs_client import protocol as P
from pydantic import ValidationError

from omgs_engine.camera import Intrinsics
from omgs_engine.config import OmgsConfig
from omgs_engine.frame import Frame

from .images import ImageError, decode_rgb
from .settings import ServerSettings
from .store import SessionStore

log = logging.getLogger("omgs.server.session")


class FrameError(Exception):
    """A frame is answered with ``ErrorAnswer(code, message)``; the session goes on."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code, self.message = code, message


@dataclass
class Answer:
    """An answer ready to send: its kind, the msgpack bytes, and when its frame arrived (monotonic)."""

    seq: int | None
    kind: str
    data: bytes
    received: float | None = None
    push_seconds: float | None = None  # time inside SlamSystem.push (pose answers)


def pack(msg: P.BaseModel) -> bytes:
    return msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)


def error_answer(seq: int | None, code: str, message: str) -> Answer:
    return Answer(seq, "error", pack(P.ErrorAnswer(seq=seq, code=code, message=message)))


ASPECT_TOLERANCE = 0.02  # a resize that rounds one side (1296x968 -> 320x239) stays well inside


def frame_intrinsics(k: list[float] | None, width: int, height: int, default: P.Intrinsics | None) -> Intrinsics:
    """The intrinsics of a ``width x height`` frame: its own ``[fx, fy, cx, cy]``, else the session's, scaled."""
    if k is not None:
        if len(k) != 4 or not all(isinstance(v, float) and math.isfinite(v) for v in k):
            raise FrameError("invalid_intrinsics", f"intrinsics must be 4 finite numbers [fx, fy, cx, cy], got {k}")
        try:
            return Intrinsics(k[0], k[1], k[2], k[3], width, height)
        except ValueError as exc:
            raise FrameError("invalid_intrinsics", str(exc)) from None
    if default is None:
        raise FrameError("intrinsics_required", "the frame has no intrinsics and the session was created without "
                         "any: send 'intrinsics': [fx, fy, cx, cy] with the frame or at session creation")
    K = Intrinsics(default.fx, default.fy, default.cx, default.cy, default.width, default.height)
    if (K.width, K.height) == (width, height):
        return K
    if abs((width / height) / (K.width / K.height) - 1.0) > ASPECT_TOLERANCE:
        # scaling would stretch fx and fy apart: a cropped or rotated frame is another camera model
        raise FrameError("intrinsics_mismatch", f"image is {width}x{height} but the session's intrinsics are for "
                         f"{K.width}x{K.height}, another aspect ratio: send this frame's own 'intrinsics' (a "
                         "rotated frame, e.g. a JPEG whose EXIF orientation turns it, needs rotated intrinsics)")
    return K.scaled(width, height)



def _freeze_startup_objects() -> None:
    """Move every object alive now (the engine's modules: torch, OpenCV, transformers... some 300k) out of the cyclic
    garbage collector's reach. A full collection then scans only what the sessions made since, instead of stopping
    every thread for 100-230 ms (measured: the tail of the live pose latency). Objects stay freed by reference
    counting; only cycles among these startup objects would never be collected."""
    gc.freeze()

class Session:
    """State of one session. Mutated only on its worker thread, read from anywhere."""

    def __init__(self, session_id: str, owner: str, store: SessionStore, settings: ServerSettings,
                 cfg: OmgsConfig, device: str, meta: dict[str, Any],
                 on_answer: Callable[[str, Answer], None] | None = None):
        self.id = session_id
        self.owner = owner
        self.store = store
        self.settings = settings
        self.cfg = cfg
        self.device = device
        self.name: str | None = meta.get("name")
        self.mode: str = meta.get("mode", "upload")
        self.created_at: float = meta.get("created_at", time.time())
        self.intrinsics = P.Intrinsics(**meta["intrinsics"]) if meta.get("intrinsics") else None
        self.first_size: tuple[int, int] | None = tuple(meta["first_size"]) if meta.get("first_size") else None
        self.state: str = "restoring"
        self.error: str | None = None
        self.system = None  # SlamSystem once created / restored
        c = store.counts()
        self.counts = {"pose": c["pose"], "skipped": c["skipped"], "error": c["error"]}
        self.last_answered = c["last_seq"]  # highest seq with a stored answer
        self.last_seen = c["last_seq"]  # highest seq accepted (answered or in flight)
        self.frames_pushed = c["frames_pushed"]
        self._finalized = meta.get("state") == "ready"
        self._on_answer = on_answer
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"omgs-session-{session_id[:6]}")
        self._checkpointed = 0
        self._ckpt_queued = False
        self._next_ckpt_try = 0
        self.stream_lock = threading.Lock()  # one stream at a time
        self._count_lock = threading.Lock()
        self.deleted = False
        self.websocket = None  # the connected stream, if any

    # ------------------------------------------------------------------------------------------------ worker

    def submit(self, fn: Callable, *args) -> Future:
        return self._worker.submit(fn, *args)

    def start(self, restore: bool) -> Future:
        """Create the engine (new session) or restore checkpoint + replay (after a restart), on the worker."""
        return self.submit(self._restore if restore else self._create)

    def _create(self) -> None:
        from omgs_engine.system import SlamSystem

        try:
            self.system = SlamSystem(self.cfg, device=self.device)
            self.state = "active"
        except Exception as exc:
            self._fail(f"engine could not start: {type(exc).__name__}: {exc}")
        _freeze_startup_objects()

    def _restore(self) -> None:
        from omgs_engine.system import SlamSystem

        t0 = time.monotonic()
        try:
            start = 0
            ck = self.store.latest_checkpoint()
            if ck is not None:
                try:
                    self.system = SlamSystem.restore(ck[1], self.cfg, device=self.device)
                    start = ck[0]
                except Exception:  # the frame log is the source of truth: replay it all
                    log.exception("session %s: checkpoint %s unusable; replaying every stored frame", self.id,
                                  ck[1].name)
            if self.system is None:
                self.system = SlamSystem(self.cfg, device=self.device)
            replayed = 0
            for idx, seq, raw in self.store.frames_from(start):
                msg = P.FrameMessage.model_validate(msgpack.unpackb(raw, raw=False))
                frame = self._to_frame(msg, idx)
                try:
                    self.system.push(frame)
                except ValueError as exc:  # was accepted before; the engine state is unchanged
                    log.warning("session %s: replayed frame seq %d rejected: %s", self.id, seq, exc)
                replayed += 1
            self._checkpointed = start
            self.state = "ready" if self._finalized else "active"
            log.info("session %s restored: checkpoint at frame %d, %d frames replayed in %.1fs", self.id, start,
                     replayed, time.monotonic() - t0)
            _freeze_startup_objects()  # after a restart too, not only for sessions created by this process
        except Exception as exc:
            log.exception("session %s: restore failed", self.id)
            self._fail(f"restore failed: {type(exc).__name__}: {exc}")

    def _fail(self, message: str) -> None:
        self.state, self.error = "failed", message

    # ------------------------------------------------------------------------------------------------ frames

    def _to_frame(self, msg: P.FrameMessage, index: int) -> Frame:
        s = self.settings
        try:
            image = decode_rgb(msg.image, s.max_image_bytes, s.max_image_side, s.max_image_pixels)
        except ImageError as exc:
            raise FrameError(exc.code, str(exc)) from None
        h, w = image.shape[:2]
        if self.first_size is not None and (w, h) != self.first_size:
            raise FrameError("resolution_changed", f"image is {w}x{h} but this session's frames are "
                             f"{self.first_size[0]}x{self.first_size[1]}")
        K = frame_intrinsics(msg.intrinsics, w, h, self.intrinsics)
        return Frame(index=index, timestamp=msg.timestamp, image=image, intrinsics=K)

    def process(self, seq: int, raw: bytes, received: float, msg: P.FrameMessage) -> Answer:
        """Worker thread: validate, decode, track, store durably; the answer to send (always one)."""
        try:
            if self.state == "failed":
                raise FrameError("session_failed", self.error or "session failed")
            if self._finalized or self.state in ("finalizing", "ready"):
                raise FrameError("session_finalized", "the session is finalized and takes no more frames")
            assert self.system is not None
            frame = self._to_frame(msg, self.frames_pushed)
            t_push = time.perf_counter()
            try:
                result = self.system.push(frame)
            except ValueError as exc:
                raise FrameError("frame_rejected", str(exc)) from None
            t_push = time.perf_counter() - t_push
            T = None if result.T_wc is None else [float(v) for v in np.asarray(result.T_wc, np.float64).reshape(-1)]
            ans = Answer(seq, "pose", pack(P.PoseAnswer(seq=seq, timestamp=msg.timestamp, T_wc=T,
                                                        status=result.status.value, keyframe=result.is_keyframe)),
                         received, t_push)
            if self.first_size is None:
                self.first_size = (frame.intrinsics.width, frame.intrinsics.height)
                k = frame.intrinsics
                meta = {"first_size": list(self.first_size)}
                if self.intrinsics is None:
                    self.intrinsics = P.Intrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width,
                                                   height=k.height)
                    meta["intrinsics"] = self.intrinsics.model_dump()
                self.store.set_meta(**meta)
            self.store.record(seq, "pose", ans.data, frame_index=self.frames_pushed, message=raw)
            self.frames_pushed += 1
            self._answered(seq, "pose")
            if (self.frames_pushed - self._checkpointed >= self.settings.checkpoint_every
                    and self.frames_pushed >= self._next_ckpt_try and not self._ckpt_queued):
                self._ckpt_queued = True
                self.submit(self.checkpoint)  # runs after this answer goes out
        except FrameError as exc:
            ans = error_answer(seq, exc.code, exc.message)
            ans.received = received
            self.store.record(seq, "error", ans.data)
            self._answered(seq, "error")
        except Exception as exc:  # an engine bug: answer it, keep the session
            log.exception("session %s: frame seq %d failed", self.id, seq)
            ans = error_answer(seq, "internal_error", f"{type(exc).__name__}: {exc}")
            ans.received = received
            self.store.record(seq, "error", ans.data)
            self._answered(seq, "error")
        return ans

    def _answered(self, seq: int, kind: str) -> None:
        with self._count_lock:
            self.counts[kind] += 1
            self.last_answered = max(self.last_answered, seq)

    def reject(self, seq: int, code: str, message: str, received: float) -> Answer:
        """Store and return an error answer for a message that consumed a new seq but is not a usable frame."""
        ans = error_answer(seq, code, message)
        ans.received = received
        self.store.record(seq, "error", ans.data)
        self._answered(seq, "error")
        return ans

    def skip(self, seq: int, reason: str, received: float) -> Answer:
        """Store and return a skipped answer (live mode)."""
        ans = Answer(seq, "skipped", pack(P.SkippedAnswer(seq=seq, reason=reason)), received)
        self.store.record(seq, "skipped", ans.data)
        self._answered(seq, "skipped")
        return ans

    def checkpoint(self, force: bool = False) -> None:
        """Worker thread: engine checkpoint covering every frame pushed so far (atomic rename).

        The engine's checkpoint waits for its mapping queue to drain, which on a CPU can take long; unless ``force``d,
        a checkpoint is postponed while the mapper is busy (tracking must not stall; the frame log already holds
        everything acknowledged, a restore replays what no checkpoint covers)."""
        self._ckpt_queued = False
        if self.system is None or self.state == "failed" or self.deleted or self.frames_pushed == self._checkpointed:
            return
        if not force and not self.system.wait_idle(timeout=0.0):
            self._next_ckpt_try = self.frames_pushed + max(1, self.settings.checkpoint_every // 10)
            return
        n = self.frames_pushed
        t0 = time.monotonic()
        try:
            self.store.write_checkpoint(n, self.system.checkpoint)
            self._checkpointed = n
            log.info("session %s: checkpoint at frame %d in %.2fs", self.id, n, time.monotonic() - t0)
        except Exception:
            log.exception("session %s: checkpoint failed (frames stay in the log; restore replays them)", self.id)

    def finalize(self) -> None:
        """Worker thread: drain the engine, final refinement, state ready, checkpoint."""
        if self.system is None or self.state == "failed":
            raise RuntimeError(self.error or "session has no engine")
        if self.state != "ready":
            self.state = "finalizing"
            try:
                self.system.finish()
            except Exception as exc:
                self._fail(f"finalize failed: {type(exc).__name__}: {exc}")
                raise
            self._finalized = True
            self.state = "ready"
            self.store.set_meta(state="ready")
        self._checkpointed = -1  # a checkpoint holding the refined map (the engine is idle after finish)
        self.checkpoint(force=True)

    def close(self, remove: bool = False) -> None:
        """Stop the engine threads and close the store (on the worker, after queued work)."""

        def _close():
            try:
                if self.system is not None:
                    self.system.close()
            except Exception:
                log.exception("session %s: engine close failed", self.id)
            if remove:
                self.store.remove()
            else:
                self.store.close()

        self.deleted = self.deleted or remove
        self.submit(_close).result()
        self._worker.shutdown(wait=True)

    # ------------------------------------------------------------------------------------------------ readers

    def engine_status(self) -> dict[str, Any]:
        return {} if self.system is None else self.system.status()

    def info(self) -> P.SessionInfo:
        st = self.engine_status()
        timings = {k: P.StageTiming(**{f: v[f] for f in ("count", "mean", "last", "p50", "p95") if f in v})
                   for k, v in st.get("timings_ms", {}).items()}
        return P.SessionInfo(
            session_id=self.id, name=self.name, mode=self.mode, state=self.state, created_at=self.created_at,
            intrinsics=self.intrinsics, window=self.settings.upload_window, next_seq=self.last_answered + 1,
            frames_received=sum(self.counts.values()), frames_tracked=int(st.get("frames_tracked", 0)),
            frames_skipped=self.counts["skipped"], frames_rejected=self.counts["error"],
            keyframes=int(st.get("keyframes", 0)), gaussians=int(st.get("gaussians", 0)), timings_ms=timings,
            queue_depths={k: int(v) for k, v in st.get("queue_depths", {}).items()},
            worker_errors=list(st.get("worker_errors", [])), backends=dict(st.get("backends", {})),
            text_queries=dict(st.get("text_queries", {})), error=self.error,
            final_refinement=st.get("final_refinement"), scale_levels=self.cfg.semantics.scale_levels,
            map_lag=st.get("map_lag"))

    def done_message(self) -> P.DoneMessage:
        i = self.info()
        return P.DoneMessage(frames_received=i.frames_received, frames_tracked=i.frames_tracked,
                             frames_skipped=i.frames_skipped, frames_rejected=i.frames_rejected,
                             keyframes=i.keyframes, gaussians=i.gaussians, next_seq=i.next_seq)


def parse_frame(obj: Any) -> tuple[P.FrameMessage | None, int | None, str | None]:
    """(message, seq, error) of a decoded client message that claims to be a frame. ``seq`` is set whenever the
    message carries a usable one (so its error can consume it)."""
    seq = obj.get("seq") if isinstance(obj, dict) else None
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        seq = None
    try:
        return P.FrameMessage.model_validate(obj), seq, None
    except ValidationError as exc:
        from .errors import validation_message

        return None, seq, validation_message(exc.errors(include_url=False))
