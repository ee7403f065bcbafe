"""Per-key limits (sessions, stored bytes, frames per second), the keys file re-read without a restart (revocation),
and keys never logged. In process, on the fake engine."""

from __future__ import annotations

import logging
import os
import time

import pytest
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from .conftest import AUTH, K320, KEY, OTHER_KEY, frame_msg, jpeg, unpack

OTHER = {"Authorization": f"Bearer {OTHER_KEY}"}


def _create(c, headers=AUTH, **body):
    return c.post("/v1/sessions", json={"intrinsics": K320, **body}, headers=headers)


def test_key_session_limit_429_without_harming_running_sessions(make_client):
    c = make_client(key_max_sessions=2, max_sessions=8)
    a, b = _create(c).json()["session_id"], _create(c).json()["session_id"]
    with c.websocket_connect(f"/v1/sessions/{a}/stream", headers=AUTH) as ws:
        unpack(ws.receive_bytes())
        ws.send_bytes(frame_msg(0, jpeg()))
        r = _create(c)
        assert r.status_code == 429 and r.json()["detail"]["code"] == "key_session_limit"
        assert r.headers["Retry-After"]
        assert _create(c, headers=OTHER).status_code == 201  # another key is not limited by this one
        ws.send_bytes(frame_msg(1, jpeg()))  # the running session goes on
        assert [unpack(ws.receive_bytes())["type"] for _ in range(2)] == ["pose", "pose"]
    assert c.delete(f"/v1/sessions/{b}", headers=AUTH).status_code == 204
    assert _create(c).status_code == 201  # a place freed: accepted again


def test_key_storage_limit_refuses_new_sessions_and_frames(make_client):
    c = make_client(key_max_bytes=60_000)
    sid = _create(c).json()["session_id"]
    img = jpeg(quality=95)
    assert len(img) > 20_000
    answers = []
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=AUTH) as ws:
        unpack(ws.receive_bytes())
        for seq in range(8):
            ws.send_bytes(frame_msg(seq, img))
            answers.append(unpack(ws.receive_bytes()))
            time.sleep(1.1)  # the storage sum is cached for a second
    codes = [a.get("code", a["type"]) for a in answers]
    assert codes[0] == "pose" and "key_storage_limit" in codes, codes
    first = codes.index("key_storage_limit")
    assert set(codes[first:]) == {"key_storage_limit"}, codes  # every later frame refused, none stored
    sess = c.app.state.manager.all()[0]
    assert [seq for _, seq, _ in sess.store.frames_from(0)] == list(range(first))
    r = _create(c)
    assert r.status_code == 403 and r.json()["detail"]["code"] == "key_storage_limit"
    # the session still serves its readers, and deleting it frees the key's storage
    assert c.get(f"/v1/sessions/{sid}/trajectory", headers=AUTH).status_code == 200
    assert c.delete(f"/v1/sessions/{sid}", headers=AUTH).status_code == 204
    assert _create(c).status_code == 201


def test_key_fps_limit_skips_live_frames_over_the_keys_rate(make_client):
    c = make_client(key_max_fps=4, max_fps=1000)
    sids = [_create(c, mode="live").json()["session_id"] for _ in range(2)]
    got = []
    with c.websocket_connect(f"/v1/sessions/{sids[0]}/stream", headers=AUTH) as w0, \
            c.websocket_connect(f"/v1/sessions/{sids[1]}/stream", headers=AUTH) as w1:
        unpack(w0.receive_bytes()), unpack(w1.receive_bytes())
        for seq in range(6):  # 12 frames at once over two sessions of one key: its bucket holds 2
            w0.send_bytes(frame_msg(seq, jpeg()))
            w1.send_bytes(frame_msg(seq, jpeg()))
        for _ in range(6):
            got.append(unpack(w0.receive_bytes()))
            got.append(unpack(w1.receive_bytes()))
    rate = [a for a in got if a["type"] == "skipped" and a["reason"] == "rate_limit"]
    assert len(rate) >= 8, got  # at most ~2 frames (+ refill) of the key pass
    assert len(got) == 12  # every frame answered
    m = c.get("/metrics", headers=AUTH).text
    assert 'omgs_key_limit_refusals_total{limit="fps"}' in m


def test_keys_file_reread_without_restart_revokes_a_key(make_client, tmp_path):
    keys = tmp_path / "keys"
    keys.write_text("# comments and blank lines are ignored\n\nfile-key-a\nfile-key-b\n")
    c = make_client(api_keys_file=keys)
    a = {"Authorization": "Bearer file-key-a"}
    b = {"Authorization": "Bearer file-key-b"}
    assert c.get("/v1/sessions", headers=a).status_code == 200
    assert c.get("/v1/sessions", headers=AUTH).status_code == 200  # OMGS_API_KEYS keys still work alongside
    sid = _create(c, headers=b).json()["session_id"]
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=b) as ws:
        unpack(ws.receive_bytes())
        ws.send_bytes(frame_msg(0, jpeg()))
        assert unpack(ws.receive_bytes())["type"] == "pose"
        keys.write_text("file-key-a\n")  # revoke b
        st = keys.stat()
        os.utime(keys, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a visible mtime change, however fast
        time.sleep(0.6)  # the mtime is checked at most every 0.5 s
        assert c.get("/v1/sessions", headers=b).status_code == 401
        assert c.get("/v1/sessions", headers=a).status_code == 200
        ws.send_bytes(frame_msg(1, jpeg()))  # the open stream of the revoked key is closed at its next frame
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_bytes()
        assert closed.value.code == 4401
    with pytest.raises(WebSocketDenialResponse) as denied, \
            c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=b) as ws:
        ws.receive_bytes()
    assert denied.value.status_code == 401
    keys.unlink()  # a deleted file accepts none of its keys
    time.sleep(0.6)
    assert c.get("/v1/sessions", headers=a).status_code == 401


def test_keys_never_logged(make_client, caplog):
    caplog.set_level(logging.DEBUG)
    c = make_client()
    sid = _create(c).json()["session_id"]
    with c.websocket_connect(f"/v1/sessions/{sid}/stream?token={KEY}&x=1") as ws:
        unpack(ws.receive_bytes())
    c.get("/v1/sessions", headers={"Authorization": "Bearer wrong-key-123"})
    text = caplog.text
    assert KEY not in text and OTHER_KEY not in text and "wrong-key-123" not in text


def test_token_cut_from_the_scope_query_string():
    from omgs_server.auth import websocket_key

    class FakeWs:
        def __init__(self, qs):
            from starlette.datastructures import Headers, QueryParams

            self.scope = {"query_string": qs}
            self.headers = Headers()
            self.query_params = QueryParams(qs)

    ws = FakeWs(b"a=1&token=secret-key")
    assert websocket_key(ws) == "secret-key"
    assert b"secret-key" not in ws.scope["query_string"] and b"a=1" in ws.scope["query_string"]
