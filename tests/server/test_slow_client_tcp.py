"""A client that stops reading, over real TCP: a real ``omgs-server`` process (uvicorn, loopback, the fake engine of
the server tests) closes its stream 4429 once its answers back up, its memory does not grow with what the client
sends, and a second session streaming beside it is answered as before.

The stuck client speaks WebSocket on a raw socket with a 4 KiB receive buffer and never reads it, so what the server
sends backs up in TCP. It floods messages of an unknown type, 2 KB each, which the server answers with an error that
quotes the type (2 KB too), so the kernel's buffers (a few MB on loopback) fill in seconds."""

from __future__ import annotations

import base64
import os
import socket
import threading
import time
from pathlib import Path

import httpx
import msgpack
from websockets.sync.client import connect

from .conftest import frame_msg, jpeg, load_script

W, H = 160, 120
K = {"fx": 130.0, "fy": 130.0, "cx": 79.5, "cy": 59.5, "width": W, "height": H}


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


def _raw_stream(srv, sid: str) -> socket.socket:
    """A WebSocket handshake on a plain socket with a 4 KiB receive buffer; the socket after the 101."""
    host, port = srv.url.split("//")[1].split(":")
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, int(port)))
    auth = srv.headers["Authorization"]
    sock.sendall((f"GET /v1/sessions/{sid}/stream HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}\r\n"
                  f"Sec-WebSocket-Version: 13\r\nAuthorization: {auth}\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)  # byte by byte: nothing after the response's head is read
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def _masked_binary_frame(payload: bytes) -> bytes:
    assert 126 <= len(payload) < 65536
    mask = os.urandom(4)
    return (bytes([0x82, 0x80 | 126]) + len(payload).to_bytes(2, "big") + mask
            + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))


def _slow_closes(srv) -> float:
    r = httpx.get(srv.url + "/metrics", headers=srv.headers, timeout=10)
    assert r.status_code == 200, r.text
    for line in r.text.splitlines():
        if line.startswith("omgs_slow_client_closes_total"):
            return float(line.split()[-1])
    return 0.0


def test_a_client_that_never_reads_is_closed_4429_and_others_go_on(tmp_path):
    fm = load_script("fault_matrix")  # its Server: a real omgs-server process, here on the fake engine
    srv = fm.Server(tmp_path / "data", fake=True).start(extra={"OMGS_MAX_OUTBOX": "16", "OMGS_SEND_TIMEOUT": "2"})
    try:
        sids = [httpx.post(srv.url + "/v1/sessions", json={"intrinsics": K, "mode": "live"}, headers=srv.headers,
                           timeout=30).json()["session_id"] for _ in range(2)]
        ws_url = srv.url.replace("http://", "ws://")
        stuck = _raw_stream(srv, sids[0])
        rss0 = _rss_mb(srv.proc.pid)
        sent = [0]
        message = _masked_binary_frame(msgpack.packb({"type": "x" * 2000}))

        def flood():  # each answered with a 2 KB error; the send blocks once the server stops reading
            try:
                for _ in range(100_000):
                    stuck.sendall(message)
                    sent[0] += 1
            except OSError:  # the server closed the connection
                pass

        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()

        # the second session streams at 10 fps meanwhile and is answered frame by frame
        latencies = []
        with connect(f"{ws_url}/v1/sessions/{sids[1]}/stream", additional_headers=srv.headers,
                     open_timeout=30) as ws:
            assert msgpack.unpackb(ws.recv(timeout=30))["type"] == "hello"
            img = jpeg(W, H)
            for seq in range(40):
                t0 = time.monotonic()
                ws.send(frame_msg(seq, img))
                ans = msgpack.unpackb(ws.recv(timeout=30))
                latencies.append(time.monotonic() - t0)
                assert ans["seq"] == seq and ans["type"] in ("pose", "skipped"), ans
                time.sleep(0.1)

        deadline = time.monotonic() + 60
        while _slow_closes(srv) < 1 and time.monotonic() < deadline:
            time.sleep(0.5)
        assert _slow_closes(srv) == 1, srv.log()[-3000:]
        assert sent[0] > 16  # the flood got past the outbox bound before the server stopped reading
        # the server's memory did not follow the flood (the fake engine holds nothing per garbage message)
        assert _rss_mb(srv.proc.pid) - rss0 < 100
        assert max(latencies) < 2.0, max(latencies)  # the other session was not held up by the stuck one
        # the stuck connection ends: reading now gives what was buffered, then the end (a close frame with 4429
        # when it got through behind the buffered answers, else the server's cut after 4 x OMGS_SEND_TIMEOUT)
        stuck.settimeout(60)
        received = b""
        try:
            while chunk := stuck.recv(1 << 20):
                received += chunk
        except ConnectionResetError:
            pass
        stuck.close()
        tail = received[-160:]  # the last frame: a close (opcode 8, unmasked) whose code is 4429, then the reason
        close_at = tail.rfind(b"\x88")
        assert close_at >= 0 and tail[close_at + 2:close_at + 4] == (4429).to_bytes(2, "big"), tail
        assert b"client_too_slow" in tail[close_at:]
        assert httpx.get(srv.url + "/healthz", timeout=10).status_code == 200
    finally:
        srv.stop()
