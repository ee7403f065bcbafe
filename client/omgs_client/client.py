"""The REST SDK: :class:`OmgsClient` (blocking, httpx) and :class:`AsyncOmgsClient` (asyncio), same methods.

    with OmgsClient("http://127.0.0.1:8000", api_key="k") as c:
        s = c.create_session(intrinsics=CameraIntrinsics.from_yaml("cam.yaml"))
        with c.stream(s.session_id) as st:
            for a in st.stream(frames): ...
        c.finalize(s.session_id)
        rgb = c.render(s.session_id, T_wc, 320, 240)                 # [240, 320, 3] uint8
        hit = c.query_point(s.session_id, T_wc, x=160, y=120)        # QueryResult: count, bbox, centroid, mask
        c.export_map(s.session_id, "map.ply"); traj = c.trajectory(s.session_id)

Server and key default to the environment (``OMGS_SERVER``, ``OMGS_API_KEY``). Every error answer raises the typed
:class:`~omgs_client.errors.OmgsError` subclass with the server's code and message.

Each call is written once, as a generator that yields its :class:`_Call` and gets the response back; the two
clients only differ in how they send it.
"""

from __future__ import annotations

import base64
import os
from collections.abc import Generator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import httpx
import numpy as np

from . import protocol as wire
from .camera import CameraIntrinsics
from .encoding import decode_image
from .errors import ConnectionFailed, OmgsError, error_from_response
from .stream import AsyncFrameStreamer, FrameStreamer, stream_url

DEFAULT_SERVER = "http://127.0.0.1:8000"

PoseLike = np.ndarray | Sequence[float] | Sequence[Sequence[float]]
IntrinsicsLike = CameraIntrinsics | wire.Intrinsics | dict | None


def pose16(T_wc: PoseLike) -> list[float]:
    """16 floats row-major from a [4, 4] matrix or 16 numbers (checked finite)."""
    a = np.asarray(T_wc, dtype=np.float64)
    if a.size != 16:
        raise ValueError(f"T_wc must be a 4x4 matrix or 16 numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("T_wc must be finite")
    return [float(v) for v in a.reshape(16)]


def wire_intrinsics(k: IntrinsicsLike) -> wire.Intrinsics | None:
    if k is None:
        return None
    if isinstance(k, wire.Intrinsics):
        return k
    if isinstance(k, CameraIntrinsics):
        return wire.Intrinsics(**k.to_dict())
    return wire.Intrinsics(**{key: k[key] for key in ("fx", "fy", "cx", "cy", "width", "height")})


def make_view(T_wc: PoseLike, width: int, height: int, intrinsics: IntrinsicsLike = None) -> wire.View:
    """The camera view a query's mask is computed on."""
    return wire.View(T_wc=pose16(T_wc), width=width, height=height, intrinsics=wire_intrinsics(intrinsics))


@dataclass(frozen=True)
class QueryResult:
    """A query's answer: the selected Gaussians' count, box and centroid, and the mask on the view (``[H, W]``
    bool) when one was asked for."""

    count: int
    bbox_min: np.ndarray | None
    bbox_max: np.ndarray | None
    centroid: np.ndarray | None
    mask: np.ndarray | None
    mask_png: bytes | None = field(repr=False)
    response: wire.QueryResponse = field(repr=False)

    @classmethod
    def from_response(cls, r: wire.QueryResponse) -> QueryResult:
        arr = lambda v: None if v is None else np.asarray(v, dtype=np.float64)  # noqa: E731
        png = base64.b64decode(r.mask_png_base64) if r.mask_png_base64 else None
        mask = None
        if png is not None:
            m = decode_image(png)
            mask = (m if m.ndim == 2 else m[..., 0]) > 127
        return cls(r.count, arr(r.bbox_min), arr(r.bbox_max), arr(r.centroid), mask, png, r)

    def save_mask(self, path: str | Path) -> Path:
        if self.mask_png is None:
            raise ValueError("this query result has no mask (ask with a view, return_mask=True)")
        path = Path(path)
        path.write_bytes(self.mask_png)
        return path


@dataclass(frozen=True)
class Trajectory:
    """A TUM trajectory: ``timestamps`` [N], ``positions`` [N, 3], ``quaternions`` [N, 4] (x, y, z, w)."""

    timestamps: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamps)

    @classmethod
    def from_tum(cls, text: str) -> Trajectory:
        rows = []
        for n, line in enumerate(text.splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 8:
                raise ValueError(f"TUM trajectory line {n} has {len(parts)} values, expected 8")
            rows.append([float(p) for p in parts])
        a = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
        return cls(a[:, 0], a[:, 1:4], a[:, 4:8])

    def matrices(self) -> np.ndarray:
        """[N, 4, 4] camera-to-world poses."""
        x, y, z, w = (self.quaternions[:, i] for i in range(4))
        n = np.sqrt(x * x + y * y + z * z + w * w)
        x, y, z, w = x / n, y / n, z / n, w / n
        T = np.zeros((len(self), 4, 4))
        T[:, 0, 0] = 1 - 2 * (y * y + z * z)
        T[:, 0, 1] = 2 * (x * y - z * w)
        T[:, 0, 2] = 2 * (x * z + y * w)
        T[:, 1, 0] = 2 * (x * y + z * w)
        T[:, 1, 1] = 1 - 2 * (x * x + z * z)
        T[:, 1, 2] = 2 * (y * z - x * w)
        T[:, 2, 0] = 2 * (x * z - y * w)
        T[:, 2, 1] = 2 * (y * z + x * w)
        T[:, 2, 2] = 1 - 2 * (x * x + y * y)
        T[:, :3, 3] = self.positions
        T[:, 3, 3] = 1
        return T

    def to_tum(self) -> str:
        return "".join(f"{t:.6f} " + " ".join(f"{v:.9g}" for v in (*p, *q)) + "\n"
                       for t, p, q in zip(self.timestamps, self.positions, self.quaternions))


@dataclass(frozen=True)
class _Call:
    method: str
    path: str
    json: Any = None
    params: dict | None = None
    timeout: float | None = None  # None: the client's default


_Gen = Generator[_Call, httpx.Response, Any]


class _Api:
    """The calls, transport-free. Subclasses run the generators."""

    def __init__(self, server: str | None, api_key: str | None, timeout: float):
        self.server = (server or os.environ.get("OMGS_SERVER") or DEFAULT_SERVER).rstrip("/")
        if "://" not in self.server:
            self.server = f"http://{self.server}"
        self.api_key = api_key if api_key is not None else os.environ.get("OMGS_API_KEY")
        self.timeout = timeout

    def _headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}

    @staticmethod
    def _check(resp: httpx.Response) -> httpx.Response:
        if resp.status_code >= 400:
            try:
                body = resp.json()
            except ValueError:
                body = resp.text
            raise error_from_response(resp.status_code, body)
        return resp

    def stream_url(self, session_id: str) -> str:
        return stream_url(self.server, session_id)

    # each returns the parsed result ------------------------------------------------------------------------

    def _health(self) -> _Gen:
        r = yield _Call("GET", "/healthz")
        return wire.Health.model_validate(r.json())

    def _metrics(self) -> _Gen:
        r = yield _Call("GET", "/metrics")
        return r.text

    def _create_session(self, name, mode, intrinsics, config) -> _Gen:
        body = wire.SessionCreate(name=name, mode=mode, intrinsics=wire_intrinsics(intrinsics), config=config)
        r = yield _Call("POST", "/v1/sessions", json=body.model_dump(mode="json", exclude_none=True))
        return wire.SessionInfo.model_validate(r.json())

    def _list_sessions(self) -> _Gen:
        r = yield _Call("GET", "/v1/sessions")
        return wire.SessionList.model_validate(r.json()).sessions

    def _get_session(self, sid) -> _Gen:
        r = yield _Call("GET", f"/v1/sessions/{_sid(sid)}")
        return wire.SessionInfo.model_validate(r.json())

    def _delete_session(self, sid) -> _Gen:
        yield _Call("DELETE", f"/v1/sessions/{_sid(sid)}")
        return None

    def _finalize(self, sid, timeout) -> _Gen:
        r = yield _Call("POST", f"/v1/sessions/{_sid(sid)}/finalize", timeout=timeout)
        return wire.SessionInfo.model_validate(r.json())

    def _render(self, sid, T_wc, width, height, intrinsics, output, text, as_png) -> _Gen:
        body = wire.RenderRequest(T_wc=pose16(T_wc), width=width, height=height,
                                  intrinsics=wire_intrinsics(intrinsics), output=output, text=text)
        r = yield _Call("POST", f"/v1/sessions/{_sid(sid)}/render", json=body.model_dump(mode="json",
                                                                                          exclude_none=True))
        return r.content if as_png else decode_image(r.content)

    def _query(self, sid, text, point, view, return_mask) -> _Gen:
        body = wire.QueryRequest(text=text, point=point, view=view, return_mask=return_mask)
        r = yield _Call("POST", f"/v1/sessions/{_sid(sid)}/query", json=body.model_dump(mode="json",
                                                                                         exclude_none=True))
        return QueryResult.from_response(wire.QueryResponse.model_validate(r.json()))

    def _trajectory_text(self, sid) -> _Gen:
        r = yield _Call("GET", f"/v1/sessions/{_sid(sid)}/trajectory", params={"format": "tum"})
        return r.text


def _sid(session_id: str) -> str:
    s = str(session_id)
    if not s or "/" in s or s in (".", "..") or any(c.isspace() for c in s):
        raise ValueError(f"not a session id: {session_id!r}")
    return s


def _point(T_wc, x, y, scale) -> wire.PointQuery:
    return wire.PointQuery(T_wc=pose16(T_wc), x=int(x), y=int(y), scale=int(scale))


def _as_view(view) -> wire.View | None:
    if view is None or isinstance(view, wire.View):
        return view
    if isinstance(view, dict):
        return make_view(view["T_wc"], view["width"], view["height"], view.get("intrinsics"))
    return make_view(*view)


class OmgsClient(_Api):
    """Blocking client of an omgs server. ``transport`` lets tests plug an ``httpx`` transport in."""

    def __init__(self, server: str | None = None, api_key: str | None = None, timeout: float = 60.0,
                 transport: httpx.BaseTransport | None = None):
        super().__init__(server, api_key, timeout)
        self._http = httpx.Client(base_url=self.server, headers=self._headers(), timeout=timeout,
                                  transport=transport, trust_env=False)

    def __enter__(self) -> OmgsClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, call: _Call, stream: bool = False) -> httpx.Response:
        timeout = self.timeout if call.timeout is None else call.timeout
        try:
            if stream:
                req = self._http.build_request(call.method, call.path, params=call.params, timeout=timeout)
                resp = self._http.send(req, stream=True)
                if resp.status_code >= 400:
                    resp.read()
                    resp.close()
            else:
                resp = self._http.request(call.method, call.path, json=call.json, params=call.params,
                                          timeout=timeout)
        except httpx.TimeoutException as e:
            raise ConnectionFailed(f"{call.method} {call.path}: no answer within {timeout} s", code="timeout") from e
        except httpx.TransportError as e:
            raise ConnectionFailed(f"cannot reach {self.server}: {e}", code="connection_failed") from e
        return self._check(resp)

    def _run(self, gen: _Gen):
        call = next(gen)
        while True:
            try:
                call = gen.send(self._send(call))
            except StopIteration as stop:
                return stop.value

    # ---------------------------------------------------------------------------------------------- calls

    def health(self) -> wire.Health:
        return self._run(self._health())

    def metrics(self) -> str:
        return self._run(self._metrics())

    def create_session(self, name: str | None = None, mode: Literal["live", "upload"] = "upload",
                       intrinsics: IntrinsicsLike = None, config: dict | None = None) -> wire.SessionInfo:
        return self._run(self._create_session(name, mode, intrinsics, config))

    def list_sessions(self) -> list[wire.SessionInfo]:
        return self._run(self._list_sessions())

    def get_session(self, session_id: str) -> wire.SessionInfo:
        return self._run(self._get_session(session_id))

    def delete_session(self, session_id: str) -> None:
        self._run(self._delete_session(session_id))

    def finalize(self, session_id: str, timeout: float = 900.0) -> wire.SessionInfo:
        """Final refinement; returns the session once ``ready``."""
        return self._run(self._finalize(session_id, timeout))

    def render(self, session_id: str, T_wc: PoseLike, width: int, height: int, *, intrinsics: IntrinsicsLike = None,
               output: wire.RenderOutput = "rgb", text: str | None = None, as_png: bool = False) -> np.ndarray | bytes:
        """A view of the map: ``rgb`` / ``features`` [H, W, 3] uint8, ``depth`` [H, W] uint16 millimetres,
        ``relevancy`` [H, W] uint8 (needs ``text``); the PNG bytes themselves with ``as_png``."""
        return self._run(self._render(session_id, T_wc, width, height, intrinsics, output, text, as_png))

    def query_text(self, session_id: str, text: str, view=None, return_mask: bool = True) -> QueryResult:
        """What matches ``text``; ``view`` (a :class:`~omgs_client.protocol.View`, ``make_view(...)`` or
        ``(T_wc, width, height)``) for a mask. Raises :class:`TextQueriesUnavailable` on a server with no
        image-text model."""
        return self._run(self._query(session_id, text, None, _as_view(view), return_mask))

    def query_point(self, session_id: str, T_wc: PoseLike, x: int, y: int, scale: int = 0, view=None,
                    return_mask: bool = True) -> QueryResult:
        """What pixel ``(x, y)`` of the view ``T_wc`` shows, at scale level ``scale`` (0 finest)."""
        return self._run(self._query(session_id, None, _point(T_wc, x, y, scale), _as_view(view), return_mask))

    def trajectory_text(self, session_id: str) -> str:
        return self._run(self._trajectory_text(session_id))

    def trajectory(self, session_id: str) -> Trajectory:
        """The tracked frames' poses (TUM)."""
        return Trajectory.from_tum(self.trajectory_text(session_id))

    def save_trajectory(self, session_id: str, path: str | Path) -> Path:
        path = Path(path)
        _atomic_write(path, self.trajectory_text(session_id).encode())
        return path

    def export_map(self, session_id: str, path: str | Path, format: Literal["ply"] = "ply") -> Path:
        """Download the map (3DGS PLY with the semantic feature fields) to ``path``, streamed; returns the path."""
        path = Path(path)
        call = _Call("GET", f"/v1/sessions/{_sid(session_id)}/map", params={"format": format}, timeout=600.0)
        resp = self._send(call, stream=True)
        tmp = path.with_name(path.name + ".part")
        try:
            with open(tmp, "wb") as f:
                for chunk in resp.iter_bytes(1 << 20):
                    f.write(chunk)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        finally:
            resp.close()
        os.replace(tmp, path)
        return path

    def stream(self, session_id: str, **kwargs) -> FrameStreamer:
        """A connected :class:`~omgs_client.stream.FrameStreamer` for the session (arguments: see
        :class:`~omgs_client.stream.AsyncFrameStreamer`). Use it as a context manager."""
        st = FrameStreamer(self.stream_url(session_id), api_key=self.api_key, **kwargs)
        st.connect()
        return st

    def events(self, session_id: str, read_timeout: float | None = 60.0):
        """The session's live events (pose, keyframe, status) as an iterator: see :mod:`omgs_client.events`."""
        from .events import iter_events

        return iter_events(self._http, _sid(session_id), read_timeout=read_timeout)


class AsyncOmgsClient(_Api):
    """Asyncio client of an omgs server: the methods of :class:`OmgsClient`, awaitable."""

    def __init__(self, server: str | None = None, api_key: str | None = None, timeout: float = 60.0,
                 transport: httpx.AsyncBaseTransport | None = None):
        super().__init__(server, api_key, timeout)
        self._http = httpx.AsyncClient(base_url=self.server, headers=self._headers(), timeout=timeout,
                                       transport=transport, trust_env=False)

    async def __aenter__(self) -> AsyncOmgsClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(self, call: _Call, stream: bool = False) -> httpx.Response:
        timeout = self.timeout if call.timeout is None else call.timeout
        try:
            if stream:
                req = self._http.build_request(call.method, call.path, params=call.params, timeout=timeout)
                resp = await self._http.send(req, stream=True)
                if resp.status_code >= 400:
                    await resp.aread()
                    await resp.aclose()
            else:
                resp = await self._http.request(call.method, call.path, json=call.json, params=call.params,
                                                timeout=timeout)
        except httpx.TimeoutException as e:
            raise ConnectionFailed(f"{call.method} {call.path}: no answer within {timeout} s", code="timeout") from e
        except httpx.TransportError as e:
            raise ConnectionFailed(f"cannot reach {self.server}: {e}", code="connection_failed") from e
        return self._check(resp)

    async def _run(self, gen: _Gen):
        call = next(gen)
        while True:
            try:
                call = gen.send(await self._send(call))
            except StopIteration as stop:
                return stop.value

    async def health(self) -> wire.Health:
        return await self._run(self._health())

    async def metrics(self) -> str:
        return await self._run(self._metrics())

    async def create_session(self, name: str | None = None, mode: Literal["live", "upload"] = "upload",
                             intrinsics: IntrinsicsLike = None, config: dict | None = None) -> wire.SessionInfo:
        return await self._run(self._create_session(name, mode, intrinsics, config))

    async def list_sessions(self) -> list[wire.SessionInfo]:
        return await self._run(self._list_sessions())

    async def get_session(self, session_id: str) -> wire.SessionInfo:
        return await self._run(self._get_session(session_id))

    async def delete_session(self, session_id: str) -> None:
        await self._run(self._delete_session(session_id))

    async def finalize(self, session_id: str, timeout: float = 900.0) -> wire.SessionInfo:
        return await self._run(self._finalize(session_id, timeout))

    async def render(self, session_id: str, T_wc: PoseLike, width: int, height: int, *,
                     intrinsics: IntrinsicsLike = None, output: wire.RenderOutput = "rgb", text: str | None = None,
                     as_png: bool = False) -> np.ndarray | bytes:
        return await self._run(self._render(session_id, T_wc, width, height, intrinsics, output, text, as_png))

    async def query_text(self, session_id: str, text: str, view=None, return_mask: bool = True) -> QueryResult:
        return await self._run(self._query(session_id, text, None, _as_view(view), return_mask))

    async def query_point(self, session_id: str, T_wc: PoseLike, x: int, y: int, scale: int = 0, view=None,
                          return_mask: bool = True) -> QueryResult:
        return await self._run(self._query(session_id, None, _point(T_wc, x, y, scale), _as_view(view),
                                           return_mask))

    async def trajectory_text(self, session_id: str) -> str:
        return await self._run(self._trajectory_text(session_id))

    async def trajectory(self, session_id: str) -> Trajectory:
        return Trajectory.from_tum(await self.trajectory_text(session_id))

    async def save_trajectory(self, session_id: str, path: str | Path) -> Path:
        path = Path(path)
        _atomic_write(path, (await self.trajectory_text(session_id)).encode())
        return path

    async def export_map(self, session_id: str, path: str | Path, format: Literal["ply"] = "ply") -> Path:
        path = Path(path)
        call = _Call("GET", f"/v1/sessions/{_sid(session_id)}/map", params={"format": format}, timeout=600.0)
        resp = await self._send(call, stream=True)
        tmp = path.with_name(path.name + ".part")
        try:
            with open(tmp, "wb") as f:
                async for chunk in resp.aiter_bytes(1 << 20):
                    f.write(chunk)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        finally:
            await resp.aclose()
        os.replace(tmp, path)
        return path

    async def stream(self, session_id: str, **kwargs) -> AsyncFrameStreamer:
        """A connected :class:`~omgs_client.stream.AsyncFrameStreamer` (``async with`` it)."""
        st = AsyncFrameStreamer(self.stream_url(session_id), api_key=self.api_key, **kwargs)
        await st.connect()
        return st

    def events(self, session_id: str, read_timeout: float | None = 60.0):
        """The session's live events as an async iterator (``async for ev in client.events(sid)``)."""
        from .events import aiter_events

        return aiter_events(self._http, _sid(session_id), read_timeout=read_timeout)


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(data)
    os.replace(tmp, path)


__all__ = ["OmgsClient", "AsyncOmgsClient", "QueryResult", "Trajectory", "make_view", "pose16", "OmgsError"]
