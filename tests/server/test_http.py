"""REST logic of the server on the fake engine, in process: auth, scoping, errors, limits, renders, queries."""

from __future__ import annotations

import base64

import cv2
import numpy as np

from .conftest import AUTH, K320, OTHER_KEY

I16 = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0]


def _create(c, **body):
    r = c.post("/v1/sessions", json={"intrinsics": K320, **body}, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()


def _err(r, status, code):
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"detail"} and body["detail"]["code"] == code, body
    assert isinstance(body["detail"]["message"], str) and body["detail"]["message"]
    return body["detail"]["message"]


def test_healthz_needs_no_key_and_everything_else_does(make_client):
    c = make_client()
    assert c.get("/healthz").json()["status"] == "ok"
    _err(c.get("/v1/sessions"), 401, "unauthorized")
    _err(c.get("/metrics"), 401, "unauthorized")
    _err(c.get("/v1/sessions", headers={"Authorization": "Bearer nope"}), 401, "unauthorized")
    _err(c.get("/v1/sessions", headers={"Authorization": "Basic abc"}), 401, "unauthorized")
    assert c.get("/v1/sessions", headers=AUTH).json() == {"sessions": []}
    assert "omgs_frames" in c.get("/metrics", headers=AUTH).text


def test_sessions_are_scoped_to_their_key(make_client):
    c = make_client()
    s = _create(c, name="mine")
    assert len(s["session_id"]) >= 32 and s["mode"] == "upload" and s["state"] == "active"
    other = {"Authorization": f"Bearer {OTHER_KEY}"}
    assert c.get("/v1/sessions", headers=other).json() == {"sessions": []}
    _err(c.get(f"/v1/sessions/{s['session_id']}", headers=other), 404, "session_not_found")
    _err(c.delete(f"/v1/sessions/{s['session_id']}", headers=other), 404, "session_not_found")
    assert [x["session_id"] for x in c.get("/v1/sessions", headers=AUTH).json()["sessions"]] == [s["session_id"]]
    assert c.delete(f"/v1/sessions/{s['session_id']}", headers=AUTH).status_code == 204
    _err(c.get(f"/v1/sessions/{s['session_id']}", headers=AUTH), 404, "session_not_found")


def test_config_overrides_are_validated(make_client):
    c = make_client()
    msg = _err(c.post("/v1/sessions", json={"config": {"mapping": {"no_such_knob": 1}}}, headers=AUTH), 422,
               "invalid_config")
    assert "no_such_knob" in msg
    _err(c.post("/v1/sessions", json={"config": {"mapping": {"iterations_per_keyframe": -3}}}, headers=AUTH), 422,
         "invalid_config")
    assert _create(c, config={"mapping": {"iterations_per_keyframe": 2}})["state"] == "active"
    for cfg in ({"weights_dir": "/etc"}, {"semantics": {"encoder": "clip", "encoder_path": "/tmp/x"}},
                {"tracking": {"mast3r": {"checkpoint": "../../x.pth"}}}):
        msg = _err(c.post("/v1/sessions", json={"config": cfg}, headers=AUTH), 422, "invalid_config")
        assert "cannot be set per session" in msg


def test_validation_errors_use_the_error_shape(make_client):
    c = make_client()
    _err(c.post("/v1/sessions", json={"mode": "fast"}, headers=AUTH), 422, "invalid_request")
    _err(c.post("/v1/sessions", content=b"{not json", headers={**AUTH, "Content-Type": "application/json"}), 422,
         "invalid_request")
    for bad in ({"fx": 0}, {"fx": -1}, {"fy": float("nan")}):
        r = c.post("/v1/sessions", content=__import__("json").dumps({"intrinsics": {**K320, **bad}}),
                   headers={**AUTH, "Content-Type": "application/json"})
        _err(r, 422, "invalid_request")
    _err(c.get("/v1/nope", headers=AUTH), 404, "not_found")
    _err(c.put("/v1/sessions", headers=AUTH), 405, "method_not_allowed")


def test_max_sessions_gives_503(make_client):
    c = make_client(max_sessions=2)
    _create(c)
    _create(c)
    msg = _err(c.post("/v1/sessions", json={}, headers=AUTH), 503, "too_many_sessions")
    assert "limit" in msg


def test_render_outputs_and_limits(make_client):
    c = make_client(max_render_side=512)
    sid = _create(c)["session_id"]
    url = f"/v1/sessions/{sid}/render"
    r = c.post(url, json={"T_wc": I16, "width": 64, "height": 48, "output": "rgb"}, headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (48, 64, 3)
    r = c.post(url, json={"T_wc": I16, "width": 64, "height": 48, "output": "depth"}, headers=AUTH)
    d = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (48, 64) and int(d[0, 0]) == 1500  # 1.5 m in mm
    _err(c.post(url, json={"T_wc": I16, "width": 64, "height": 48, "output": "relevancy"}, headers=AUTH), 422,
         "invalid_request")
    _err(c.post(url, json={"T_wc": I16, "width": 64, "height": 48, "output": "relevancy", "text": "chair"},
                headers=AUTH), 409, "text_queries_unavailable")
    _err(c.post(url, json={"T_wc": I16, "width": 4096, "height": 48}, headers=AUTH), 422, "render_too_large")
    _err(c.post(url, json={"T_wc": I16[:15], "width": 64, "height": 48}, headers=AUTH), 422, "invalid_request")
    bad = list(I16)
    bad[0] = 5.0  # not a rotation
    _err(c.post(url, json={"T_wc": bad, "width": 64, "height": 48}, headers=AUTH), 422, "invalid_pose")
    _err(c.post(url, json={"T_wc": I16, "width": 64, "height": 48, "text": "x" * 500, "output": "relevancy"},
                headers=AUTH), 422, "query_too_long")


def test_render_needs_intrinsics_when_the_session_has_none(make_client):
    c = make_client()
    sid = c.post("/v1/sessions", json={}, headers=AUTH).json()["session_id"]
    _err(c.post(f"/v1/sessions/{sid}/render", json={"T_wc": I16, "width": 64, "height": 48}, headers=AUTH), 422,
         "intrinsics_required")
    r = c.post(f"/v1/sessions/{sid}/render", json={"T_wc": I16, "width": 64, "height": 48, "intrinsics": K320},
               headers=AUTH)
    assert r.status_code == 200


def test_query_point_and_text(make_client):
    c = make_client()
    sid = _create(c)["session_id"]
    url = f"/v1/sessions/{sid}/query"
    r = c.post(url, json={"point": {"T_wc": I16, "x": 9, "y": 4, "scale": 1},
                          "view": {"T_wc": I16, "width": 32, "height": 24}}, headers=AUTH)
    assert r.status_code == 200, r.text
    q = r.json()
    assert q["count"] == 3 and q["centroid"] == [0.5, 0.5, 0.5] and q["mask_pixels"] == 50
    mask = cv2.imdecode(np.frombuffer(base64.b64decode(q["mask_png_base64"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (24, 32) and int((mask > 0).sum()) == 50
    _err(c.post(url, json={"point": {"T_wc": I16, "x": 400, "y": 4}}, headers=AUTH), 422, "invalid_request")
    _err(c.post(url, json={"text": "chair"}, headers=AUTH), 409, "text_queries_unavailable")
    _err(c.post(url, json={"text": "c" * 201}, headers=AUTH), 422, "query_too_long")
    _err(c.post(url, json={}, headers=AUTH), 422, "invalid_request")


def test_no_request_path_reaches_the_filesystem(make_client, tmp_path):
    c = make_client()
    for sid in ("..", "..%2F..%2Fetc", "%2E%2E", "a" * 300, "x/../../y"):
        r = c.get(f"/v1/sessions/{sid}", headers=AUTH)
        assert r.status_code == 404 and r.json()["detail"]["code"] in ("session_not_found", "not_found")
    from omgs_server.store import session_dir

    for bad in ("../x" * 5, "a" * 15, "abc/def" * 3, "."):
        try:
            session_dir(tmp_path, bad)
        except ValueError:
            continue
        raise AssertionError(f"{bad!r} accepted")


def test_keys_generated_when_none_and_no_auth_off_loopback(tmp_path):
    import pytest
    from omgs_server.app import StartupError, resolve_keys
    from omgs_server.settings import ServerSettings

    s = ServerSettings(data_dir=tmp_path / "d", api_keys="")
    ring, key = resolve_keys(s)
    assert key and len(key) >= 32 and ring.owner(key) is not None and ring.owner("guess") is None
    assert (tmp_path / "d" / "api_key").stat().st_mode & 0o077 == 0
    assert resolve_keys(s)[1] == key  # kept across restarts: sessions stay reachable
    assert resolve_keys(ServerSettings(data_dir=tmp_path, auth_disabled=True, host="127.0.0.1"))[0].disabled
    with pytest.raises(StartupError, match="non-loopback"):
        resolve_keys(ServerSettings(data_dir=tmp_path, auth_disabled=True, host="0.0.0.0"))


def test_cli_refuses_auth_off_on_public_address(tmp_path):
    import os
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "omgs_server.cli", "--host", "0.0.0.0", "--port", "1",
                        "--data-dir", str(tmp_path)], env={**os.environ, "OMGS_AUTH_DISABLED": "true"},
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "non-loopback" in r.stderr


def test_cli_states_bad_settings_and_a_bad_engine_config_before_binding(tmp_path, monkeypatch, capsys):
    from omgs_server.cli import main

    monkeypatch.setenv("OMGS_MAX_SESSIONS", "many")
    assert main(["--port", "1", "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "invalid setting (max_sessions: Input should be a valid integer" in err and "Traceback" not in err
    monkeypatch.delenv("OMGS_MAX_SESSIONS")
    bad = tmp_path / "engine.yaml"
    bad.write_text("mapping:\n  nope: 1\n")
    for path, text in ((tmp_path / "none.yaml", "config file not found"), (bad, "mapping.nope: Extra inputs")):
        assert main(["--port", "1", "--data-dir", str(tmp_path), "--engine-config", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"omgs-server: engine config {path}: ") and text in err
    assert not (tmp_path / "api_key").exists()  # refused before anything was set up


def test_oversized_rest_body_gets_413(make_client):
    c = make_client(max_body_bytes=4096)
    r = c.post("/v1/sessions", content=b"{" + b" " * 10000 + b"}", headers={**AUTH, "Content-Type": "application/json"})
    _err(r, 413, "request_too_large")
    assert _create(c)["state"] == "active"


def test_session_ids_and_keys_never_start_with_a_dash(make_client, monkeypatch, tmp_path):
    """A token starting with '-' reads as an option on a command line (omgs-client status -Xy..., --resume -Xy...):
    the server draws again. Forced here by a token source whose first draws start with '-'."""
    from types import SimpleNamespace

    from omgs_server import tokens
    from omgs_server.auth import load_or_generate_key

    assert not any(tokens.new_token(24).startswith("-") for _ in range(2000))
    c = make_client()
    draws = iter(["-" + "a" * 31, "-" + "b" * 31, "c" * 32, "-" + "d" * 42, "e" * 43])
    monkeypatch.setattr(tokens, "secrets", SimpleNamespace(token_urlsafe=lambda n: next(draws)))
    assert _create(c)["session_id"] == "c" * 32
    assert load_or_generate_key(tmp_path) == ("e" * 43, True)
