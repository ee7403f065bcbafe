"""The REST SDK against an httpx mock of the contract: bodies sent, answers parsed, errors typed."""

from __future__ import annotations

import asyncio
import base64
import json

import cv2
import httpx
import numpy as np
import pytest
from omgs_client import (
    AsyncOmgsClient,
    AuthError,
    BadRequest,
    CameraIntrinsics,
    NotFound,
    OmgsClient,
    ServerBusy,
    TextQueriesUnavailable,
    Trajectory,
    make_view,
)
from omgs_client.errors import ConnectionFailed, SessionBusy, error_from_response

SESSION = {"session_id": "abcdefghijklmnop", "mode": "upload", "state": "active", "created_at": 1.0, "window": 8,
           "next_seq": 0, "intrinsics": {"fx": 100.0, "fy": 100.0, "cx": 79.5, "cy": 59.5, "width": 160,
                                         "height": 120}}
TUM = "# timestamp tx ty tz qx qy qz qw\n0.0 0 0 0 0 0 0 1\n0.5 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n"


def _err(status, code, msg):
    return httpx.Response(status, json={"detail": {"code": code, "message": msg}})


def _png(img):
    return cv2.imencode(".png", img)[1].tobytes()


def handler(seen: list):
    def h(req: httpx.Request) -> httpx.Response:
        seen.append(req)
        if req.headers.get("authorization") != "Bearer k":
            return _err(401, "unauthorized", "missing or unknown API key")
        p, m = req.url.path, req.method
        body = json.loads(req.content) if req.content else None
        if p == "/v1/sessions" and m == "POST":
            return httpx.Response(201, json={**SESSION, "name": body.get("name")})
        if p == "/v1/sessions" and m == "GET":
            return httpx.Response(200, json={"sessions": [SESSION]})
        if p == "/v1/sessions/missing_session_id":
            return _err(404, "session_not_found", "no session missing_session_id")
        if p.endswith("/render"):
            if body["width"] > 4096:
                return _err(422, "render_too_large", "too large")
            if body["output"] == "depth":
                return httpx.Response(200, content=_png(np.full((body["height"], body["width"]), 1234, np.uint16)))
            img = np.zeros((body["height"], body["width"], 3), np.uint8)
            img[..., 2] = 255  # blue in RGB -> red channel in BGR for OpenCV
            return httpx.Response(200, content=cv2.imencode(".png", img[..., ::-1])[1].tobytes())
        if p.endswith("/query"):
            if body.get("text"):
                return _err(409, "text_queries_unavailable", "no image-text model on this server")
            mask = np.zeros((body["view"]["height"], body["view"]["width"]), np.uint8)
            mask[:10, :20] = 255
            return httpx.Response(200, json={"count": 42, "bbox_min": [0, 0, 0], "bbox_max": [1, 1, 1],
                                             "centroid": [0.5, 0.5, 0.5], "mask_pixels": 200,
                                             "mask_png_base64": base64.b64encode(_png(mask)).decode(),
                                             "mask_width": mask.shape[1], "mask_height": mask.shape[0]})
        if p.endswith("/trajectory"):
            assert req.url.params["format"] == "tum"
            return httpx.Response(200, text=TUM)
        if p.endswith("/map"):
            return httpx.Response(200, content=b"ply\nformat binary_little_endian 1.0\n" + bytes(5000))
        if p.endswith("/finalize"):
            return httpx.Response(200, json={**SESSION, "state": "ready"})
        if m == "DELETE":
            return httpx.Response(204)
        if p.endswith("/busy"):
            return _err(503, "too_many_sessions", "limit 4 reached")
        return _err(404, "not_found", "no such route")

    return h


def test_sync_client_calls(tmp_path):
    seen: list[httpx.Request] = []
    k = CameraIntrinsics.from_fov(160, 120)
    with OmgsClient("http://omgs.test", api_key="k", transport=httpx.MockTransport(handler(seen))) as c:
        info = c.create_session(name="walk", intrinsics=k)
        assert info.session_id == SESSION["session_id"] and info.name == "walk"
        sent = json.loads(seen[-1].content)
        assert sent["mode"] == "upload" and sent["intrinsics"]["width"] == 160 and "config" not in sent
        assert [s.session_id for s in c.list_sessions()] == [SESSION["session_id"]]
        sid = info.session_id
        T = np.eye(4)
        T[0, 3] = 2.0
        rgb = c.render(sid, T, 32, 24)
        assert rgb.shape == (24, 32, 3) and rgb[0, 0].tolist() == [0, 0, 255]
        assert json.loads(seen[-1].content)["T_wc"][3] == 2.0
        depth = c.render(sid, T, 32, 24, output="depth")
        assert depth.dtype == np.uint16 and depth[0, 0] == 1234
        png = c.render(sid, T, 32, 24, as_png=True)
        assert png[:4] == b"\x89PNG"
        r = c.query_point(sid, T, 5, 6, scale=1, view=make_view(T, 40, 30))
        sent = json.loads(seen[-1].content)
        assert sent["point"] == {"T_wc": [float(v) for v in T.reshape(-1)], "x": 5, "y": 6, "scale": 1}
        assert r.count == 42 and r.mask.shape == (30, 40) and r.mask.sum() == 200 and r.centroid.tolist() == [.5] * 3
        assert r.save_mask(tmp_path / "m.png").read_bytes()[:4] == b"\x89PNG"
        with pytest.raises(TextQueriesUnavailable) as ei:
            c.query_text(sid, "a red chair", view=(T, 40, 30))
        assert ei.value.code == "text_queries_unavailable" and ei.value.status == 409
        traj = c.trajectory(sid)
        assert len(traj) == 2 and traj.positions[1].tolist() == [1, 2, 3]
        M = traj.matrices()[1]
        assert np.allclose(M[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]]) and np.allclose(M[:3, 3], [1, 2, 3])
        assert Trajectory.from_tum(traj.to_tum()).timestamps.tolist() == [0.0, 0.5]
        out = c.export_map(sid, tmp_path / "map.ply")
        assert out.read_bytes().startswith(b"ply\n") and out.stat().st_size > 5000
        assert not (tmp_path / "map.ply.part").exists()
        assert c.finalize(sid).state == "ready"
        c.delete_session(sid)
        with pytest.raises(NotFound) as ei:
            c.get_session("missing_session_id")
        assert ei.value.message == "no session missing_session_id"
        with pytest.raises(BadRequest):
            c.render(sid, T, 5000, 24)
        with pytest.raises(ValueError, match="4x4"):
            c.render(sid, np.eye(3), 32, 24)
        with pytest.raises(ValueError, match="session id"):
            c.get_session("../etc")
    with OmgsClient("http://omgs.test", api_key="wrong", transport=httpx.MockTransport(handler(seen))) as c:
        with pytest.raises(AuthError) as ei:
            c.list_sessions()
        assert ei.value.code == "unauthorized" and ei.value.status == 401


def test_async_client_calls(tmp_path):
    async def main():
        seen: list = []
        async with AsyncOmgsClient("http://omgs.test", api_key="k",
                                   transport=httpx.MockTransport(handler(seen))) as c:
            info = await c.create_session()
            rgb = await c.render(info.session_id, np.eye(4), 16, 8)
            traj = await c.trajectory(info.session_id)
            path = await c.export_map(info.session_id, tmp_path / "a.ply")
            with pytest.raises(NotFound):
                await c.get_session("missing_session_id")
            return rgb, traj, path

    rgb, traj, path = asyncio.run(main())
    assert rgb.shape == (8, 16, 3) and len(traj) == 2 and path.stat().st_size > 5000


def test_env_defaults_and_connection_errors(monkeypatch):
    monkeypatch.setenv("OMGS_SERVER", "127.0.0.1:1")
    monkeypatch.setenv("OMGS_API_KEY", "envkey")
    c = OmgsClient(timeout=2)
    assert c.server == "http://127.0.0.1:1" and c.api_key == "envkey"
    assert c.stream_url("s") == "ws://127.0.0.1:1/v1/sessions/s/stream"
    with pytest.raises(ConnectionFailed):
        c.health()
    c.close()


def test_error_mapping():
    e = error_from_response(503, {"detail": {"code": "too_many_sessions", "message": "limit"}})
    assert isinstance(e, ServerBusy) and (e.code, e.message, e.status) == ("too_many_sessions", "limit", 503)
    assert isinstance(error_from_response(409, {"detail": {"code": "session_busy", "message": ""}}), SessionBusy)
    e = error_from_response(422, {"detail": [{"loc": ["body", "width"], "msg": "must be > 0"}]})
    assert isinstance(e, BadRequest) and e.message == "width: must be > 0"
    e = error_from_response(418, "teapot")
    assert isinstance(e, BadRequest) and e.code == "http_418"
