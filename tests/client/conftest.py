"""Fixtures of the tests that run the SDK and the CLI against a real CPU-mode ``omgs-server`` (one per module)."""

from __future__ import annotations

from pathlib import Path

import pytest
from client_live_server import ServerProcess, write_scene_video


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A real ``omgs-server`` process (CPU, embedded default engine) on a free loopback port, for the module."""
    srv = ServerProcess(tmp_path_factory.mktemp("omgs-data"))
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def video(request, tmp_path_factory) -> tuple[Path, Path]:
    """The synthetic scene as a video and its intrinsics YAML, of the requesting module's ``N_FRAMES`` frames of
    ``W`` x ``H`` pixels."""
    m = request.module
    return write_scene_video(tmp_path_factory.mktemp("video"), m.N_FRAMES, m.W, m.H)
