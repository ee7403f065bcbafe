"""A client that never reads its answers cannot grow the server's memory: the outbox is bounded, the stream is closed
4429 (client_too_slow) once a send is blocked and the outbox is over the bound, every answer stays stored, and a
reconnect gets the unsent answers again. In process, with the sends blocked as TCP backpressure blocks them."""

from __future__ import annotations

import threading
import time

import msgpack
import pytest

from .conftest import AUTH, frame_msg, jpeg, unpack

KEY = "slow-key"
K = {"fx": 260.0, "fy": 260.0, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240}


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
