"""Weights registry and the resumable, hash-checked fetch, against a loopback HTTP server with Range support."""

from __future__ import annotations

import hashlib
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from omgs_engine.weights import (
    MAST3R_FILE,
    REGISTRY,
    Expected,
    FetchError,
    download,
    fetch_model,
    resolve_weights_dir,
    status,
)

PAYLOAD = bytes(range(256)) * 400  # 102400 bytes
SHA = hashlib.sha256(PAYLOAD).hexdigest()


class _Server:
    """Serves ``files`` (path -> bytes); ``cut`` (path -> n) sends only n bytes of the first GET, then hangs up;
    ``hub`` paths answer HEAD with a 302 and the hub's hash headers."""

    def __init__(self):
        self.files: dict[str, bytes] = {}
        self.cut: dict[str, int] = {}
        self.hub_headers: dict[str, dict[str, str]] = {}
        self.log: list[tuple[str, str, str | None]] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a):
                pass

            def do_HEAD(self):
                outer.log.append(("HEAD", self.path, None))
                if self.path not in outer.files:
                    self.send_response(404)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                self.send_response(302)
                self.send_header("Location", self.path)
                for k, v in outer.hub_headers.get(self.path, {}).items():
                    self.send_header(k, v)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def do_GET(self):
                rng = self.headers.get("Range")
                outer.log.append(("GET", self.path, rng))
                data = outer.files.get(self.path)
                if data is None:
                    self.send_response(404)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                start = int(rng.split("=")[1].split("-")[0]) if rng else 0
                if start >= len(data) and rng:
                    self.send_response(416)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                body = data[start:]
                self.send_response(206 if rng else 200)
                if rng:
                    self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                n = outer.cut.pop(self.path, None)
                if n is not None:
                    self.wfile.write(body[:n])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(body)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server():
    with _Server() as s:
        yield s


def _client():
    import httpx

    return httpx.Client(timeout=5.0)


def test_full_download(server, tmp_path):
    server.files["/f.bin"] = PAYLOAD
    with _client() as c:
        sha = download(c, server.url + "/f.bin", tmp_path / "f.bin", Expected("sha256", SHA, "test"))
    assert sha == SHA and (tmp_path / "f.bin").read_bytes() == PAYLOAD
    assert not (tmp_path / "f.bin.part").exists()


def test_resume_after_a_cut(server, tmp_path):
    server.files["/f.bin"] = PAYLOAD
    server.cut["/f.bin"] = 30000
    with _client() as c:
        with pytest.raises(FetchError, match="interrupted after 30000 bytes"):
            download(c, server.url + "/f.bin", tmp_path / "f.bin", Expected("sha256", SHA, "test"))
        assert (tmp_path / "f.bin.part").stat().st_size == 30000 and not (tmp_path / "f.bin").exists()
        download(c, server.url + "/f.bin", tmp_path / "f.bin", Expected("sha256", SHA, "test"))
    assert (tmp_path / "f.bin").read_bytes() == PAYLOAD
    assert server.log[-1] == ("GET", "/f.bin", "bytes=30000-")


def test_sha_mismatch_leaves_no_file(server, tmp_path):
    server.files["/f.bin"] = PAYLOAD
    with _client() as c, pytest.raises(FetchError, match="sha256 mismatch"):
        download(c, server.url + "/f.bin", tmp_path / "f.bin", Expected("sha256", "0" * 64, "test"))
    assert not (tmp_path / "f.bin").exists() and not (tmp_path / "f.bin.part").exists()


def test_prefix_and_git_blob_checks(server, tmp_path):
    server.files["/f.bin"] = PAYLOAD
    git = hashlib.sha1(b"blob %d\0" % len(PAYLOAD) + PAYLOAD).hexdigest()
    with _client() as c:
        download(c, server.url + "/f.bin", tmp_path / "a.bin", Expected("sha256-prefix", SHA[:8], "test"))
        download(c, server.url + "/f.bin", tmp_path / "b.bin", Expected("git-sha1", git, "test"))
        with pytest.raises(FetchError, match="sha256-prefix mismatch"):
            download(c, server.url + "/f.bin", tmp_path / "c.bin", Expected("sha256-prefix", "deadbeef", "test"))


def test_fetch_hub_folder_uses_published_hashes(server, tmp_path, monkeypatch):
    """A Hugging Face folder entry: weights checked by X-Linked-Etag sha256, small files by the git-blob ETag;
    a missing model.safetensors falls back to pytorch_model.bin."""
    entry = REGISTRY["siglip-b16"]
    for f in entry.files:
        if f.name == "model.safetensors":
            server.files["/repo/pytorch_model.bin"] = PAYLOAD
            server.hub_headers["/repo/pytorch_model.bin"] = {"X-Linked-Etag": f'"{SHA}"', "ETag": '"abc"'}
        else:
            data = f"{{\"name\": \"{f.name}\"}}".encode()
            server.files[f"/repo/{f.name}"] = data
            git = hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()
            server.hub_headers[f"/repo/{f.name}"] = {"ETag": f'W/"{git}"'}
    got = fetch_model("siglip-b16", tmp_path, url=server.url + "/repo", log=lambda *a: None)
    folder = tmp_path / entry.folder
    assert len(got) == len(entry.files) and (folder / "pytorch_model.bin").read_bytes() == PAYLOAD
    assert next(r for r in status(tmp_path) if r["name"] == "siglip-b16")["present"]
    # a tampered file on the server fails its published hash
    server.files["/repo/config.json"] = b"tampered"
    (folder / "config.json").unlink()
    with pytest.raises(FetchError, match="git-sha1 mismatch"):
        fetch_model("siglip-b16", tmp_path, url=server.url + "/repo", log=lambda *a: None)
    assert not (folder / "config.json").exists()


def test_cli_fetch_single_file_needs_a_hash(server, tmp_path, capsys):
    from omgs_engine.cli import main

    server.files["/m.pth"] = PAYLOAD
    args = ["weights", "--weights-dir", str(tmp_path), "fetch", "mast3r", "--url", server.url + "/m.pth"]
    assert main(args) == 2 and "no public sha256" in capsys.readouterr().err
    assert main(args + ["--sha256", "1" * 64]) == 1 and not (tmp_path / MAST3R_FILE).exists()
    assert main(args + ["--sha256", SHA]) == 0 and (tmp_path / MAST3R_FILE).read_bytes() == PAYLOAD
    assert main(["weights", "--weights-dir", str(tmp_path), "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out.splitlines()[-1])["models"]}
    assert rows["mast3r"]["present"] and not rows["mast3r"]["commercial_use"] and not rows["sam-vit-huge"]["present"]
    assert rows["mast3r"]["licence"] == "CC BY-NC-SA 4.0"


def test_registry_and_weights_dir(monkeypatch, tmp_path):
    assert {"mast3r", "sam-vit-base", "sam-vit-huge", "clip-vit-b16", "siglip-b16", "lpips-alex",
            "lpips-alex-backbone"} <= set(REGISTRY)
    assert REGISTRY["mast3r"].files[0].url == (
        "https://download.europe.naverlabs.com/ComputerVision/MASt3R/" + MAST3R_FILE)
    monkeypatch.setenv("OMGS_WEIGHTS_DIR", str(tmp_path))
    assert resolve_weights_dir() == tmp_path
    assert resolve_weights_dir("/elsewhere") == __import__("pathlib").Path("/elsewhere")
    monkeypatch.delenv("OMGS_WEIGHTS_DIR")
    assert str(resolve_weights_dir()).endswith(".cache/omgs/weights")
    with pytest.raises(ValueError, match="unknown model"):
        fetch_model("nope", tmp_path)
