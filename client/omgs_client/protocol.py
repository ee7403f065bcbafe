"""Wire contract v1 of the omgs mapping server, defined once: every REST body / response and every msgpack WebSocket
message is a pydantic model here. The server imports these models to validate what arrives and to build what it sends;
the SDK imports them to build requests and to parse answers. Nothing here needs torch.

Conventions
-----------
- Poses are 4x4 camera-to-world ``T_wc`` matrices, sent as 16 floats, row-major.
- Intrinsics are pinhole ``fx, fy, cx, cy`` in pixels (pixel centres at integer coordinates, OpenCV), for an image of
  ``width x height``. Focal lengths must be > 0, every value finite.
- Errors, REST: HTTP 4xx/5xx with ``{"detail": {"code": str, "message": str}}`` (:class:`ErrorResponse`), FastAPI's
  own validation errors included (code ``invalid_request``, HTTP 422). Codes are listed in :data:`ERROR_CODES`.
- Auth: ``Authorization: Bearer <key>`` on every route but ``/healthz``; on the WebSocket the header or ``?token=<key>``.
  A session is visible only to the key that created it (others get 404 ``session_not_found``).

The frame stream: ``WS /v1/sessions/{session_id}/stream``
---------------------------------------------------------
Every message in both directions is one binary WebSocket message holding one msgpack map.

1. On connect the server sends :class:`HelloMessage` first: the session's ``mode``, the flow-control ``window``, and
   ``next_seq`` (one more than the highest seq the session has answered, 0 for a new session) — a client that
   reconnects after a drop or a server restart goes on from ``next_seq``.
2. The client sends :class:`FrameMessage` s (``seq`` strictly increasing over the session's whole life, across
   connections) and finally :class:`EndMessage`.
3. The server answers **exactly one** message per frame seq: :class:`PoseAnswer`, :class:`SkippedAnswer` or
   :class:`ErrorAnswer`. After ``end`` (once every frame before it is answered) it sends :class:`DoneMessage` with the
   final counts and closes the socket (code 1000). A message that is not a frame at all (bad msgpack, no valid seq)
   gets an :class:`ErrorAnswer` with ``seq = None``; the connection and the session stay up.

``PoseAnswer.T_wc`` is ``None`` only while the tracker is initialising (``status == "initializing"``, no map yet);
every later frame gets a pose.

Seq rules (duplicates)
    - ``seq`` greater than every seq seen so far: a new frame.
    - ``seq`` already answered (e.g. resent after a reconnect because its answer never arrived): the server sends the
      **stored answer again**, identical to the first one, and does not process the frame a second time. So resending
      the unanswered tail after a reconnect is always safe.
    - ``seq`` lower than the highest seen but never answered, or equal to a frame still in flight on this connection:
      ``ErrorAnswer`` with code ``non_monotonic_seq`` (nothing stored, nothing processed).
    A frame that has a new seq but is rejected (corrupt image, bad intrinsics, over a limit) consumes its seq: its
    error answer is stored and sent again for a resend of that seq.

Modes (chosen at session creation, default ``upload``)
    - ``upload`` (a recorded video): nothing is skipped. Flow control is a bounded window: at most ``window`` frames
      (from :class:`HelloMessage`) may be unanswered. The server stops reading the socket while ``window`` frames are
      in flight, so a client that sends more simply blocks in TCP backpressure; a well-behaved client keeps its own
      count and waits for an answer before sending frame ``window + 1``. The server also paces reading to at most
      ``max_fps`` frames per second (no frame is dropped for that).
    - ``live`` (a phone): the server keeps up by skipping stale frames. When a newer frame arrives while an older one
      is still waiting for the tracker, the older one is answered ``SkippedAnswer(reason="stale")``; frames arriving
      faster than ``max_fps`` are answered ``SkippedAnswer(reason="rate_limit")``. If the connection drops while a
      frame waits, that frame was never answered (nor stored): send it again after reconnecting.
    In both modes answers leave in the order the messages were read (so in seq order for a well-behaved client).

Close codes: 1000 after ``done``; 1001 the session was deleted; 1009 a message over the hard size limit; 4401 the
API key was revoked while the stream was open; 4429 ``client_too_slow``: more than the server's ``max_outbox``
answers waited to be sent, or one could not be sent for ``send_timeout`` seconds, because the client does not read
them (every answer is stored: reconnect and resend the unanswered tail, reading as you go). 4401 and 4429 are fatal
for the SDK (no reconnect loop). Per-key frame rates: over ``OMGS_KEY_MAX_FPS`` a live frame is answered
``SkippedAnswer(reason="rate_limit")`` and an upload stream is read more slowly.

Durability: an answer is sent only after the frame (as received) and the answer are stored in the session's data
directory, so every acknowledged frame survives a crash (kill -9 included) and a restart; the server restores the
last engine checkpoint and replays the stored frames after it.

REST (all under ``/v1``)
------------------------
``POST /sessions`` :class:`SessionCreate` -> 201 :class:`SessionInfo`; ``GET /sessions`` -> :class:`SessionList`;
``GET /sessions/{id}`` -> :class:`SessionInfo`; ``DELETE /sessions/{id}`` -> 204;
``POST /sessions/{id}/render`` :class:`RenderRequest` -> ``image/png`` (rgb: 8-bit RGB; depth: **16-bit grayscale in
millimetres**, 0 = empty, clipped at 65535; features: 8-bit RGB PCA colouring; relevancy: 8-bit grayscale,
round(255 * relevancy));
``POST /sessions/{id}/query`` :class:`QueryRequest` -> :class:`QueryResponse`;
``GET /sessions/{id}/map?format=ply`` -> 3DGS PLY; ``GET /sessions/{id}/trajectory?format=tum`` -> text/plain;
``POST /sessions/{id}/finalize`` -> :class:`SessionInfo` (state ``ready``); ``GET /healthz`` -> :class:`Health`;
``GET /metrics`` -> Prometheus text.
"""

from __future__ import annotations

import math
from typing import Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator

PROTOCOL_VERSION = 1

#: Error codes the server uses (REST ``detail.code`` and WebSocket ``ErrorAnswer.code``).
ERROR_CODES = {
    "unauthorized": "missing or unknown API key (401)",
    "session_not_found": "no such session for this key (404)",
    "too_many_sessions": "the server's session limit is reached (503)",
    "invalid_request": "request body or parameters fail validation (422)",
    "request_too_large": "REST request body over the server's limit (413)",
    "invalid_config": "per-session config override rejected by the engine's config models (422)",
    "invalid_intrinsics": "intrinsics zero, negative, NaN or infinite (422 / frame error)",
    "invalid_pose": "T_wc not 16 finite numbers of a rigid or similarity transform (422)",
    "intrinsics_required": "no intrinsics in the request, the frame or the session (422 / frame error)",
    "render_too_large": "render width/height over the server's limit (422)",
    "query_too_long": "query text over the server's limit (422)",
    "text_queries_unavailable": "no image-text model is configured on this server (409)",
    "session_busy": "another stream is already connected to this session (409)",
    "session_not_ready": "the session cannot serve this yet (e.g. restoring, no map yet) (409)",
    "session_finalized": "the session is finalized and takes no more frames (409 / frame error)",
    "session_failed": "the session's engine failed (500)",
    "not_found": "no such route (404)",
    "method_not_allowed": "wrong HTTP method (405)",
    "internal_error": "unexpected server error (500)",
    "storage_error": "the server's disk refused the write (full, read-only): nothing was stored, the frame is not "
                     "acknowledged; send the same seq again later (503 / frame error)",
    # WebSocket frame errors
    "bad_message": "not a msgpack map, unknown type, or missing / mistyped fields",
    "message_too_large": "WebSocket message over max_message_bytes",
    "image_too_large": "image bytes over max_image_bytes",
    "resolution_too_large": "image width/height over the limit",
    "resolution_changed": "image resolution differs from the session's first frame",
    "intrinsics_mismatch": "the first frame's aspect ratio differs from the session's intrinsics (send its own)",
    "corrupt_image": "the image bytes are not a decodable JPEG or PNG",
    "non_monotonic_seq": "seq not greater than the highest seen and not an answered seq",
    "frame_rejected": "the engine rejected the frame (its message says why)",
    # per-key limits (OMGS_KEY_MAX_*)
    "key_session_limit": "this API key holds its limit of sessions (429)",
    "key_storage_limit": "this API key's sessions store their limit of bytes (403 / frame error)",
    "client_too_slow": "the stream's client did not read its answers: closed with code 4429",
}

#: Why a frame's ``device_pose`` was not used or was down-weighted (``PoseAnswer.device_pose_reason`` starts so).
DEVICE_POSE_VERDICTS = {
    "used": "the device pose was used as a prior at full weight",
    "down_weighted": "used with less weight (the device reported limited tracking or a low confidence)",
    "rejected": "not used for this frame: NaN / infinite, not a rigid transform, a wild jump, or the device "
                "reported no tracking (the reason says which); the frame itself is tracked as usual",
    "ignored": "the session's config disables device priors",
}

DeviceTrackingState = Literal["normal", "limited", "not_available"]
PoseSource = Literal["tracked", "device", "rotation_only", "motion_model"]


class _Wire(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _check_pose16(v: list[float]) -> list[float]:
    if len(v) != 16:
        raise ValueError(f"T_wc must be 16 floats (4x4 row-major), got {len(v)}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError("T_wc must be finite")
    return v


# -------------------------------------------------------------------------------------------------------------- REST


class Intrinsics(_Wire):
    """Pinhole intrinsics of an image of ``width x height`` pixels."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)


Mode = Literal["live", "upload"]
SessionState = Literal["restoring", "active", "finalizing", "ready", "failed"]
RenderOutput = Literal["rgb", "depth", "features", "relevancy"]
TrackStatusName = Literal["initializing", "tracking", "lost", "relocalized"]


class SessionCreate(_Wire):
    """``POST /v1/sessions``. ``config`` is a nested dict of engine config overrides (validated, unknown keys -> 422
    ``invalid_config``). ``intrinsics`` apply to every frame that carries none (scaled if the frame's size differs)."""

    name: str | None = Field(None, max_length=200)
    mode: Mode = "upload"
    intrinsics: Intrinsics | None = None
    config: dict[str, Any] | None = None


class StageTiming(BaseModel):
    """Engine stage timings in milliseconds (p50 / p95 over a recent window, when the engine gives them)."""

    count: int
    mean: float
    last: float
    p50: float | None = None
    p95: float | None = None


class FinalRefinement(BaseModel):
    """Progress of the final map refinement (``finalize``): it stops after ``iterations_planned`` iterations
    (``mapping.final_iterations``) or ``seconds_budget`` seconds (``mapping.final_seconds``), whichever comes first."""

    iterations_done: int
    iterations_planned: int
    seconds_elapsed: float
    seconds_budget: float | None = Field(None, description="None: no time limit")
    seconds_left: float | None = Field(None, description="estimate: the smaller of the budget left and the "
                                       "iterations left at the rate so far (None: no budget and no iteration yet)")
    done: bool = False


class MapLag(BaseModel):
    """How far the map is behind the tracker: keyframes made, inserted (their Gaussians are in the map, so renders
    and queries see them) and optimised (``mapping.iterations_per_keyframe`` mapping iterations since insertion)."""

    keyframes_made: int
    keyframes_inserted: int
    keyframes_optimised: int
    seconds_behind: float = Field(description="seconds since the oldest keyframe not yet in the map was made (0: all "
                                  "are in)")
    max_insert_delay_s: float = Field(description="the longest a keyframe waited to enter the map so far")


class KeyframeSeeding(BaseModel):
    """What the last keyframe added to the map (``mapping.seed_unexplained``)."""

    keyframe: int
    candidates: int = Field(description="its pointmap samples with confidence")
    explained: int = Field(description="of those, the ones the map already explained (not seeded)")
    seeded: int = Field(description="Gaussians it added")


class MapGrowth(BaseModel):
    """How the map grows with the scene: Gaussians seeded where the map did not explain a keyframe yet, samples left
    out because it did, and the budget ``mapping.max_gaussians`` with what it pruned. Totals over the map's life."""

    max_gaussians: int = Field(description="the budget (0: none)")
    budget_pruned: int = Field(description="Gaussians dropped to keep the budget (the least opaque first)")
    seeded: int = Field(description="Gaussians the keyframes seeded")
    explained: int = Field(description="pointmap samples not seeded because the map already explained them")
    last_keyframe: KeyframeSeeding | None = None


class SessionInfo(BaseModel):
    """A session's description and status (``POST``/``GET /v1/sessions/{id}``, ``finalize``)."""

    session_id: str
    name: str | None = None
    mode: Mode
    state: SessionState
    created_at: float = Field(description="unix time")
    intrinsics: Intrinsics | None = None
    window: int = Field(description="upload-mode flow-control window (frames in flight)")
    next_seq: int = Field(description="one more than the highest seq answered (0 if none)")
    frames_received: int = Field(0, description="frames answered with a pose, skipped or error")
    frames_tracked: int = 0
    frames_skipped: int = 0
    frames_rejected: int = 0
    keyframes: int = 0
    gaussians: int = 0
    timings_ms: dict[str, StageTiming] = Field(default_factory=dict)
    queue_depths: dict[str, int] = Field(default_factory=dict)
    worker_errors: list[str] = Field(default_factory=list)
    backends: dict[str, str] = Field(default_factory=dict)
    text_queries: dict[str, Any] = Field(default_factory=dict)
    device: dict[str, Any] | None = Field(None, description="device pose priors, when frames carry them: the "
                                          "session's world (device or frontend), whether the device pose carries a "
                                          "lost frontend, per-verdict counts, and the alignment (scale, scale_std, "
                                          "residual_m, rotation_residual_deg, pairs, jumps)")
    error: str | None = Field(None, description="why the session failed (state 'failed')")
    scale_levels: int | None = Field(None, description="S, the scale levels of point queries: 0 (finest, the "
                                     "smallest masks) .. S - 1 (coarsest, the largest)")
    final_refinement: FinalRefinement | None = Field(None, description="progress of the final refinement, once "
                                                     "finalize has started it")
    storage_error: str | None = Field(None, description="the last write error while the session's storage refuses "
                                      "writes (its frames get storage_error answers); None once writes work")
    recovery: dict[str, Any] | None = Field(None, description="what opening the session's storage found and "
                                            "repaired after a crash or damage: problems, answers_lost, frames_lost, "
                                            "seqs_lost [first, last], checkpoints_skipped; None if it was whole")
    map_lag: MapLag | None = Field(None, description="how far the map is behind the tracker (None before the "
                                   "engine starts)")
    map_growth: MapGrowth | None = Field(None, description="how the map grows: seeded, explained, the budget and what "
                                         "it pruned (None before the engine starts)")
    intrinsics_estimate: dict[str, Any] | None = Field(
        None, description="with system.estimate_focal: the focal length estimated from the first frames (f, std, "
        "rel_std, pairs, models, state 'collecting' / 'estimated' / 'fallback' with the reason) and, once bundle "
        "adjustment refined it, 'refined' (f, std, adjustments): the focal length tracked with now. None otherwise")


class SessionList(BaseModel):
    sessions: list[SessionInfo]


class RenderRequest(_Wire):
    """``POST /v1/sessions/{id}/render`` -> ``image/png``. Without ``intrinsics`` the session's are scaled to
    ``width x height``. ``text`` is required for ``output="relevancy"``."""

    T_wc: list[float]
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    intrinsics: Intrinsics | None = None
    output: RenderOutput = "rgb"
    text: str | None = None

    _pose = field_validator("T_wc")(_check_pose16)


class View(_Wire):
    """A camera view for a query: the mask is computed on it. Without ``intrinsics`` the session's are scaled."""

    T_wc: list[float]
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    intrinsics: Intrinsics | None = None

    _pose = field_validator("T_wc")(_check_pose16)


class PointQuery(_Wire):
    """Select what the pixel ``(x, y)`` of the view ``T_wc`` shows, at scale level ``scale`` (0 = finest). The image
    size and intrinsics come from ``QueryRequest.view`` when given, else from the session's intrinsics."""

    T_wc: list[float]
    x: int = Field(ge=0)
    y: int = Field(ge=0)
    scale: int = Field(0, ge=0)

    _pose = field_validator("T_wc")(_check_pose16)


class QueryRequest(_Wire):
    """``POST /v1/sessions/{id}/query``: exactly one of ``text`` and ``point``. With ``view`` (or for a point query)
    the answer carries the 2D mask on that view as a PNG (8-bit, 0 / 255) in base64 when ``return_mask``."""

    text: str | None = None
    point: PointQuery | None = None
    view: View | None = None
    return_mask: bool = True


class QueryResponse(BaseModel):
    count: int = Field(description="selected Gaussians")
    bbox_min: list[float] | None = None
    bbox_max: list[float] | None = None
    centroid: list[float] | None = None
    mask_png_base64: str | None = None
    mask_width: int | None = None
    mask_height: int | None = None
    mask_pixels: int | None = Field(None, description="pixels set in the mask")


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorResponse(BaseModel):
    detail: ErrorDetail


class Health(BaseModel):
    status: Literal["ok", "degraded"] = Field("ok", description="degraded: the server is up but some session's "
                                              "storage refuses writes (its frames get storage_error answers)")
    version: str
    protocol: int = PROTOCOL_VERSION
    device: str
    sessions: int
    storage_degraded: int = Field(0, description="sessions whose storage refuses writes now")
    storage_errors: int = Field(0, description="writes that failed since the server started")


# --------------------------------------------------------------------------------------------------------- WebSocket


class FrameMessage(_Wire):
    """client -> server. ``image``: JPEG or PNG bytes. ``intrinsics``: ``[fx, fy, cx, cy]`` for this frame's size;
    without them the session's intrinsics are used (scaled to the image size).

    Optional device pose prior (a phone's or headset's own tracking, ARKit / ARCore): ``device_pose`` is the camera's
    pose in the device's world, 16 floats row-major camera-to-world like ``T_wc`` (metres, gravity-aligned; the
    camera axes of OpenCV: x right, y down, z forward, see docs/device-poses.md for ARKit's and ARCore's); ``gravity``
    the gravity direction in that world (3 floats); ``device_confidence`` in [0, 1] and ``device_tracking_state`` the
    device's own verdict on the pose. A device pose that is not finite, not rigid or jumps wildly is not used for
    that frame (``PoseAnswer.device_pose`` says so, with the reason); the frame is tracked as usual."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=True, strict=True)

    type: Literal["frame"] = "frame"
    seq: int = Field(ge=0, le=2**62)
    timestamp: float
    image: bytes
    intrinsics: list[float] | None = None
    device_pose: list[float] | None = None
    gravity: list[float] | None = None
    device_confidence: float | None = None
    device_tracking_state: DeviceTrackingState | None = None

    @field_validator("device_pose", "gravity", "device_confidence", mode="before")
    @classmethod
    def _numbers(cls, v: Any, info) -> Any:
        n = {"device_pose": 16, "gravity": 3}.get(info.field_name)
        if v is None:
            return v
        if n is None:  # device_confidence
            return float(v) if isinstance(v, int) and not isinstance(v, bool) else v
        if not isinstance(v, (list, tuple)) or len(v) != n:
            what = "16 floats (4x4 row-major camera-to-world)" if n == 16 else "3 floats"
            raise ValueError(f"{info.field_name} must be {what}, got "
                             f"{len(v) if isinstance(v, (list, tuple)) else type(v).__name__}")
        if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
            raise ValueError(f"{info.field_name} must hold numbers only")
        return [float(x) for x in v]

    @field_validator("timestamp", mode="before")
    @classmethod
    def _ts(cls, v: Any) -> Any:
        if isinstance(v, bool):
            raise ValueError("timestamp must be a number")
        if isinstance(v, int):
            v = float(v)
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError("timestamp must be finite")
        return v

    @field_validator("intrinsics", mode="before")
    @classmethod
    def _k(cls, v: Any) -> Any:
        if v is None:
            return v
        if not isinstance(v, (list, tuple)) or len(v) != 4:
            raise ValueError("intrinsics must be [fx, fy, cx, cy]")
        return [float(x) if isinstance(x, int) and not isinstance(x, bool) else x for x in v]


class EndMessage(_Wire):
    """client -> server: the stream is over; the server answers the frames in flight, then :class:`DoneMessage`."""

    type: Literal["end"] = "end"


class HelloMessage(BaseModel):
    """server -> client, first message on every connection."""

    type: Literal["hello"] = "hello"
    protocol: int = PROTOCOL_VERSION
    session_id: str
    mode: Mode
    window: int
    next_seq: int
    max_fps: float
    max_message_bytes: int


class PoseAnswer(BaseModel):
    """The pose of one frame. ``T_wc`` is in the session's world: the device's (metric, gravity-aligned) once the
    session has accepted a device pose, else the frontend's. While initialising it is None, or a provisional pose
    (``provisional: true``, rotation only, from the homography of the tracks) that a later answer or ``GET
    /trajectory`` refines; with device poses, the device's own pose (``pose_source: "device"``). ``pose_source``:
    ``tracked`` (the frontend), ``device`` (the device pose carries the frame: before initialisation, while the
    frontend is lost), ``rotation_only`` (provisional) or ``motion_model`` (lost, no device)."""

    type: Literal["pose"] = "pose"
    seq: int
    timestamp: float
    T_wc: list[float] | None = Field(description="16 floats row-major; None only while initializing")
    status: TrackStatusName
    keyframe: bool = False
    provisional: bool = Field(False, description="the pose is a rotation-only estimate made while initialising")
    pose_source: PoseSource | None = None
    device_pose: Literal["used", "down_weighted", "rejected", "ignored"] | None = Field(
        None, description="what became of the frame's device pose (None: the frame had none)")
    device_pose_reason: str | None = None


class SkippedAnswer(BaseModel):
    type: Literal["skipped"] = "skipped"
    seq: int
    reason: Literal["stale", "rate_limit"]


class ErrorAnswer(BaseModel):
    type: Literal["error"] = "error"
    seq: int | None = Field(description="None when the message had no valid seq")
    code: str
    message: str


class DoneMessage(BaseModel):
    """server -> client after ``end``: the session's counts over its whole life."""

    type: Literal["done"] = "done"
    frames_received: int
    frames_tracked: int
    frames_skipped: int
    frames_rejected: int
    keyframes: int
    gaussians: int
    next_seq: int


ClientMessage = Union[FrameMessage, EndMessage]
ServerMessage = Union[HelloMessage, PoseAnswer, SkippedAnswer, ErrorAnswer, DoneMessage]
FrameAnswer = Union[PoseAnswer, SkippedAnswer, ErrorAnswer]

_SERVER_TYPES: dict[str, type[BaseModel]] = {
    "hello": HelloMessage, "pose": PoseAnswer, "skipped": SkippedAnswer, "error": ErrorAnswer, "done": DoneMessage,
}


def parse_server_message(obj: dict[str, Any]) -> ServerMessage:
    """A decoded msgpack map from the server -> its model (raises ``ValueError`` on an unknown type)."""
    if not isinstance(obj, dict) or obj.get("type") not in _SERVER_TYPES:
        raise ValueError(f"not a server message: {obj!r:.200}")
    return _SERVER_TYPES[obj["type"]].model_validate(obj)


def encode(msg: BaseModel) -> bytes:
    """A wire message -> msgpack bytes (``None`` fields kept, as the contract lists them)."""
    import msgpack

    return msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True)


def decode(data: bytes) -> Any:
    """msgpack bytes -> Python object (raw bytes stay ``bytes``, strings ``str``)."""
    import msgpack

    return msgpack.unpackb(data, raw=False, strict_map_key=True)


__all__ = [
    "DEVICE_POSE_VERDICTS",
    "ERROR_CODES",
    "PROTOCOL_VERSION",
    "ClientMessage",
    "DeviceTrackingState",
    "DoneMessage",
    "EndMessage",
    "ErrorAnswer",
    "ErrorDetail",
    "ErrorResponse",
    "FrameAnswer",
    "FrameMessage",
    "Health",
    "HelloMessage",
    "Intrinsics",
    "Mode",
    "PointQuery",
    "PoseAnswer",
    "PoseSource",
    "QueryRequest",
    "QueryResponse",
    "RenderOutput",
    "RenderRequest",
    "ServerMessage",
    "SessionCreate",
    "SessionInfo",
    "FinalRefinement",
    "MapLag",
    "SessionList",
    "SessionState",
    "SkippedAnswer",
    "StageTiming",
    "View",
    "decode",
    "encode",
    "parse_server_message",
]
