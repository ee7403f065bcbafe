"""Fixtures for the server tests: an in-process app on the fake engine, and helpers to speak the stream protocol."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest

KEY = "test-key-1"
OTHER_KEY = "test-key-2"
AUTH = {"Authorization": f"Bearer {KEY}"}  # pass dict(AUTH) to TestClient.websocket_connect: it adds its own headers
K320 = {"fx": 260.0, "fy": 260.0, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240}


def jpeg(width: int = 320, height: int = 240, seed: int = 0, quality: int = 85) -> bytes:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def frame_msg(seq: int, image: bytes, ts: float | None = None, **extra) -> bytes:
    return msgpack.packb({"type": "frame", "seq": seq, "timestamp": seq / 30.0 if ts is None else ts,
                          "image": image, **extra}, use_bin_type=True)


END = msgpack.packb({"type": "end"})


def unpack(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)


@pytest.fixture
def fake_engine(monkeypatch):
    from omgs_engine import system

    from .fake_engine import FakeSlamSystem

    FakeSlamSystem.track_seconds = 0.0
    FakeSlamSystem.restored_frames = []
    monkeypatch.setattr(system, "SlamSystem", FakeSlamSystem)
    return FakeSlamSystem


@pytest.fixture
def make_client(tmp_path, fake_engine):
    """make_client(**settings) -> a started TestClient on a fresh app (same data dir across calls = a restart)."""
    from fastapi.testclient import TestClient
    from omgs_server.app import create_app
    from omgs_server.settings import ServerSettings

    clients = []

    def make(**overrides):
        s = ServerSettings(data_dir=tmp_path / "data", api_keys=f"{KEY},{OTHER_KEY}", fsync=False, **overrides)
        c = TestClient(create_app(s))
        c.__enter__()
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture(scope="session")
def ray_cluster():
    """A real one-node Ray cluster on loopback (2 CPUs, no GPU), started once for the whole run and stopped at its
    end; yields its address (HOST:PORT) for ``omgs-server --engine ray --ray-address``. The test process stays
    connected to it as a driver (to find and kill engine actors)."""
    ray = pytest.importorskip("ray") if os.environ.get("CI") != "true" else __import__("ray")
    ray.init(address="local", num_cpus=2, num_gpus=0, include_dashboard=False, _node_ip_address="127.0.0.1", namespace="omgs-tests",
             log_to_driver=False, configure_logging=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def load_script(name: str):
    """``scripts/<name>.py`` as a module (the scripts are no package): the tests run the same code as the script."""
    import importlib.util

    scripts = Path(__file__).resolve().parents[2] / "scripts"  # on sys.path (tests/conftest.py): their helpers
    spec = importlib.util.spec_from_file_location(name, scripts / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
