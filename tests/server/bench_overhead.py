"""The server's own share of the pose latency (prints, does not assert; not collected by pytest).

The real app under uvicorn on loopback, with the engine replaced by the zero-time stand-in of ``fake_engine.py``, so
what is measured is the stream path alone: WebSocket, msgpack, JPEG decoding, storage (with or without fsync), the
session worker hand-offs and sending.

    .venv/bin/python -m tests.server.bench_overhead [--fsync 0|1] [--frames 300] [--fps 30]
"""

from __future__ import annotations

import argparse
import socket
import tempfile
import threading
import time

import httpx
import msgpack
import numpy as np
import uvicorn
from websockets.sync.client import connect

from omgs_engine import system

from .conftest import K320, jpeg
from .fake_engine import FakeSlamSystem


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--fsync", type=int, default=1)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--fps", type=float, default=30.0)
    args = p.parse_args()
    system.SlamSystem = FakeSlamSystem  # the stand-in: poses from the frame index, no work
    from omgs_server.app import create_app
    from omgs_server.settings import ServerSettings

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = create_app(ServerSettings(data_dir=tempfile.mkdtemp(), api_keys="k", fsync=bool(args.fsync)))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           ws="websockets-sansio"))
    threading.Thread(target=server.run, daemon=True).start()
    while not server.started:
        time.sleep(0.05)
    headers = {"Authorization": "Bearer k"}
    sid = httpx.post(f"http://127.0.0.1:{port}/v1/sessions", json={"intrinsics": K320, "mode": "live"},
                     headers=headers).json()["session_id"]
    images = [jpeg(seed=i, quality=90) for i in range(10)]
    lat = []
    with connect(f"ws://127.0.0.1:{port}/v1/sessions/{sid}/stream", additional_headers=headers) as ws:
        ws.recv()
        t0 = time.perf_counter()
        for seq in range(args.frames):
            delay = t0 + seq / args.fps - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            t = time.perf_counter()
            ws.send(msgpack.packb({"type": "frame", "seq": seq, "timestamp": seq / args.fps,
                                   "image": images[seq % 10]}))
            msgpack.unpackb(ws.recv())
            lat.append((time.perf_counter() - t) * 1000)
    lat = np.array(lat)
    print(f"fsync={bool(args.fsync)} JPEG {np.mean([len(i) for i in images]) / 1024:.0f} KiB, {args.frames} frames: "
          f"round trip ms p50 {np.percentile(lat, 50):.1f} p99 {np.percentile(lat, 99):.1f}")
    server.should_exit = True


if __name__ == "__main__":
    main()
