"""Helpers for the integration tests: a real ``omgs-server`` process in CPU mode on a free loopback port, and a
loopback TCP proxy whose connections the test can cut (a dropped network link, as the client sees it)."""

from __future__ import annotations

import os
import select
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path

import httpx
from script_support import free_port, server_command

API_KEY = "testkey"


class ServerProcess:
    """``omgs-server --host 127.0.0.1 --port P --device cpu --data-dir DIR`` with ``OMGS_API_KEYS=testkey``."""

    def __init__(self, data_dir: Path, startup_timeout: float = 90.0):
        self.data_dir = data_dir
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = data_dir.parent / f"server-{self.port}.log"
        cmd = server_command()
        env = {**os.environ, "OMGS_API_KEYS": API_KEY, "OMGS_FSYNC": "false"}
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([*cmd, "--host", "127.0.0.1", "--port", str(self.port), "--device", "cpu",
                                      "--data-dir", str(data_dir), "--log-level", "warning"],
                                     stdout=self._log, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + startup_timeout
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"omgs-server exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1.0, trust_env=False).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"omgs-server not healthy after {startup_timeout} s:\n{self.log_tail()}")
            time.sleep(0.2)

    def log_tail(self, n: int = 4000) -> str:
        try:
            return self.log_path.read_bytes()[-n:].decode(errors="replace")
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()


class CuttableProxy:
    """Forwards ``127.0.0.1:port`` to ``127.0.0.1:target``; :meth:`cut` resets every open connection at once (the
    listener stays, so the client can reconnect through it)."""

    def __init__(self, target_port: int):
        self.target_port = target_port
        self._lsock = socket.socket()
        self._lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._lsock.bind(("127.0.0.1", 0))
        self._lsock.listen(16)
        self.port = self._lsock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self._pairs: list[threading.Event] = []
        self._lock = threading.Lock()
        self._stopped = False
        self.accepted = 0
        self.cuts = 0
        threading.Thread(target=self._accept_loop, daemon=True).start()

    def _accept_loop(self) -> None:
        while not self._stopped:
            try:
                c, _ = self._lsock.accept()
            except OSError:
                return
            try:
                u = socket.create_connection(("127.0.0.1", self.target_port))
            except OSError:
                c.close()
                continue
            cut = threading.Event()
            with self._lock:
                self._pairs.append(cut)
                self.accepted += 1
            threading.Thread(target=self._pump, args=(c, u, cut), daemon=True).start()

    @staticmethod
    def _pump(a: socket.socket, b: socket.socket, cut: threading.Event) -> None:
        """Both directions of one connection, on one thread, so a cut can reset both sockets right away."""
        peer = {a: b, b: a}
        try:
            while not cut.is_set():
                ready, _, _ = select.select([a, b], [], [], 0.05)
                for s in ready:
                    data = s.recv(65536)
                    if not data:
                        return
                    peer[s].sendall(data)
        except OSError:
            pass
        finally:
            for s in (a, b):
                try:
                    if cut.is_set():  # RST, no FIN: the link just dies
                        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    s.close()
                except OSError:
                    pass

    def cut(self) -> None:
        """Reset every open connection (RST, no close handshake); new connections are accepted as before."""
        with self._lock:
            pairs, self._pairs = self._pairs, []
            self.cuts += 1
        for ev in pairs:
            ev.set()

    def close(self) -> None:
        self._stopped = True
        self._lsock.close()
        self.cut()


def write_scene_video(d: Path, frames: int, width: int, height: int) -> tuple[Path, Path]:
    """Synthetic scene 0 as ``d/scene.mp4`` and its intrinsics as ``d/intrinsics.yaml`` (the keys of the shared TUM
    intrinsics.yaml), for the CLI tests' uploads."""
    from omgs_engine.datasets.synthetic import render_sequence, write_video

    seq = render_sequence(0, frames=frames, width=width, height=height)
    path = write_video(seq, d / "scene.mp4")
    k = seq.intrinsics
    yaml = d / "intrinsics.yaml"
    yaml.write_text(f"width: {k.width}\nheight: {k.height}\nfx: {k.fx}\nfy: {k.fy}\ncx: {k.cx}\ncy: {k.cy}\n")
    return path, yaml
