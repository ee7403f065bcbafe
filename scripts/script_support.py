"""What the scripts that drive a real ``omgs-server`` share: a free loopback port, a local server process, and the
synthetic scene's frames as JPEGs.

The scripts are no package: each imports this module from its own folder (``sys.path[0]`` when run as a script;
the tests that load a script put ``scripts/`` on ``sys.path`` first).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def server_command() -> list[str]:
    """The installed ``omgs-server`` beside this Python, or the module when it is not installed."""
    exe = Path(sys.executable).with_name("omgs-server")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "omgs_server.cli"]


def start_server(data_dir: Path, log_path: Path, env: dict[str, str], args: list[str] = (), device: str = "cpu",
                 timeout: float = 120.0, cwd: Path | None = None) -> tuple[subprocess.Popen, str]:
    """Start ``omgs-server`` on a free loopback port (``env`` added to this process's environment, its output to
    ``log_path``) and wait until ``/healthz`` answers; (process, base URL). Raises RuntimeError, with the process
    killed, when it exits or does not answer within ``timeout`` seconds."""
    import httpx

    port = free_port()
    cmd = server_command() + ["--host", "127.0.0.1", "--port", str(port), "--device", device, "--data-dir",
                              str(data_dir), *args]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, cwd=cwd, env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"omgs-server exited with {proc.returncode} (log: {log_path})")
        try:
            if httpx.get(url + "/healthz", timeout=1.0).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    proc.wait()
    raise RuntimeError(f"omgs-server did not answer /healthz in {timeout:.0f} s (log: {log_path})")


def synthetic_jpegs(n: int, width: int, height: int, quality: int = 92, seed: int = 0
                    ) -> tuple[list[tuple[float, bytes]], dict[str, float]]:
    """``n`` frames of the synthetic scene ``seed`` as (timestamp, JPEG bytes), and their intrinsics as the API
    takes them (fx, fy, cx, cy, width, height)."""
    import cv2

    from omgs_engine.datasets.synthetic import render_sequence

    out = []
    for f in render_sequence(seed, frames=n, width=width, height=height):
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        out.append((f.timestamp, buf.tobytes()))
    K = f.intrinsics
    return out, {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height}
