"""A client that never reads its answers (or reads one a second) cannot grow the server's memory: the outbox is
bounded, the stream is closed 4429 (client_too_slow) past it, every answer stays stored, and other sessions are not
slowed. On a real omgs-server (uvicorn, TCP backpressure); the close path in process too."""

from __future__ import annotations

import socket
import threading
import time

import httpx
import msgpack
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from .conftest import AUTH, frame_msg, jpeg, unpack
from .live_server import ServerProcess

KEY = "slow-key"
K = {"fx": 260.0, "fy": 260.0, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240}


def _synthetic(n: int):
    """(jpegs, intrinsics dict) of the synthetic scene at 160x120 (the real engine tracks it)."""
    import cv2

    from omgs_engine.datasets.synthetic import render_sequence

    out = []
    for f in render_sequence(0, frames=n, width=160, height=120):
        out.append(cv2.imencode(".jpg", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))[1].tobytes())
    k = f.intrinsics
    return out, {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}


def _rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("slow")
    srv = ServerProcess(d / "data", KEY, env={"OMGS_MAX_OUTBOX": "64", "OMGS_SEND_TIMEOUT": "30",
                                              "OMGS_FSYNC": "false", "OMGS_MAX_FPS": "1000"}).start()
    yield srv
    srv.stop()


def _session(srv, K, mode="upload") -> str:
    r = httpx.post(srv.url + "/v1/sessions", json={"intrinsics": K, "mode": mode, "config": {
        "mapping": {"iterations_per_keyframe": 2, "pixel_stride": 4}}}, headers=srv.headers, timeout=60)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def _stuck_connection(srv, sid):
    """A WebSocket whose socket reads almost nothing: tiny receive buffer, and the client never calls recv."""
    sock = socket.create_connection(("127.0.0.1", srv.port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    return connect(f"{srv.ws_url}/v1/sessions/{sid}/stream?token={KEY}", sock=sock, max_queue=1, max_size=None,
                   open_timeout=30, close_timeout=2)


def test_stuck_client_closed_4429_memory_bounded_others_not_slowed(server):
    imgs, k = _synthetic(40)
    stuck_sid, other_sid = _session(server, k), _session(server, k)
    ws = _stuck_connection(server, stuck_sid)
    sent = {"n": 0}
    stop = threading.Event()

    def flood():  # garbage: each message gets an error answer the client never reads
        try:
            while not stop.is_set() and sent["n"] < 400_000:
                ws.send(b"\xc1" * 8)
                sent["n"] += 1
        except Exception:  # noqa: BLE001 - the server closed, or stopped reading (send blocked then failed)
            pass

    t = threading.Thread(target=flood, daemon=True)
    rss = [_rss_mb(server.proc.pid)]
    t.start()
    # meanwhile another session streams normally: its answers keep coming quickly
    lat = []
    with connect(f"{server.ws_url}/v1/sessions/{other_sid}/stream", additional_headers=server.headers,
                 max_size=None, open_timeout=30) as good:
        msgpack.unpackb(good.recv(timeout=30))
        for seq in range(40):
            t0 = time.monotonic()
            good.send(frame_msg(seq, imgs[seq]))
            a = msgpack.unpackb(good.recv(timeout=60))
            lat.append(time.monotonic() - t0)
            assert a["seq"] == seq and a["type"] == "pose", a
            rss.append(_rss_mb(server.proc.pid))
    deadline = time.monotonic() + 60
    metrics = ""
    while time.monotonic() < deadline:
        metrics = httpx.get(server.url + "/metrics", headers=server.headers).text
        if "omgs_slow_client_closes_total 1.0" in metrics:
            break
        rss.append(_rss_mb(server.proc.pid))
        time.sleep(0.5)
    stop.set()
    assert "omgs_slow_client_closes_total 1.0" in metrics, f"no 4429 close after {sent['n']} unread answers"
    rss.append(_rss_mb(server.proc.pid))
    # the client now reads: the answers buffered before the bound, then the close with its code
    got = 0
    try:
        while True:
            ws.recv(timeout=10)
            got += 1
    except ConnectionClosed:
        pass
    except TimeoutError:
        pytest.fail(f"no close frame after {got} answers")
    assert ws.close_code == 4429 and "client_too_slow" in (ws.close_reason or ""), (ws.close_code, ws.close_reason, got, sent, [ln for ln in server.log().splitlines() if "slow" in ln or "4429" in ln or "rror" in ln][-8:])
    ws.close()
    print(f"\nstuck client: {sent['n']} unread messages sent, {got} answers buffered, closed 4429; server RSS "
          f"{min(rss):.0f}-{max(rss):.0f} MiB; other session p max {max(lat) * 1000:.0f} ms")
    assert max(rss) - rss[0] < 150, rss  # the flood's answers did not pile up in the server
    assert sorted(lat)[len(lat) // 2] < 1.0 and max(lat) < 10.0, lat
    # the stuck session is usable again: reconnect, the stream goes on
    with connect(f"{server.ws_url}/v1/sessions/{stuck_sid}/stream", additional_headers=server.headers,
                 max_size=None, open_timeout=30) as again:
        hello = msgpack.unpackb(again.recv(timeout=30))
        again.send(frame_msg(hello["next_seq"], imgs[0]))
        assert msgpack.unpackb(again.recv(timeout=60))["type"] == "pose"
    assert KEY not in server.log(), "the ?token= key reached the server's log"


def test_outbox_bound_closes_in_process(make_client, monkeypatch):
    """The same close path without TCP: sends block (a stuck peer), the outbox passes max_outbox, the stream ends
    with 4429 and the frames handed over are still answered and stored."""
    from starlette.websockets import WebSocket, WebSocketDisconnect

    c = make_client(max_outbox=8, send_timeout=30, max_fps=1000)
    r = c.post("/v1/sessions", json={"intrinsics": K}, headers=AUTH)
    sid = r.json()["session_id"]
    blocked = threading.Event()
    real_send = WebSocket.send_bytes

    async def stuck_send(self, data):
        import asyncio

        if blocked.is_set() and msgpack.unpackb(data).get("type") != "hello":
            await asyncio.sleep(3600)
        return await real_send(self, data)

    monkeypatch.setattr(WebSocket, "send_bytes", stuck_send)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=AUTH) as ws:
        assert unpack(ws.receive_bytes())["type"] == "hello"
        blocked.set()
        for seq in range(3):
            ws.send_bytes(frame_msg(seq, jpeg()))
        for _ in range(40):
            ws.send_bytes(b"\xc1")
        with pytest.raises(WebSocketDisconnect) as closed:
            while True:
                ws.receive_bytes()
    assert closed.value.code == 4429
    sess = c.app.state.manager.all()[0]
    deadline = time.monotonic() + 10
    while sess.last_answered < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [seq for _, seq, _ in sess.store.frames_from(0)] == [0, 1, 2]  # answered and stored, never sent
    blocked.clear()
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=AUTH) as ws:
        assert unpack(ws.receive_bytes())["next_seq"] == 3
        ws.send_bytes(frame_msg(1, jpeg()))  # its answer never reached the client: resent from the store
        assert unpack(ws.receive_bytes())["seq"] == 1
