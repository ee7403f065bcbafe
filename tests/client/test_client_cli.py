"""The ``omgs-client`` CLI end to end against in-test fakes: REST through an httpx mock, the stream through the
loopback contract server. Upload (progress, finalize, downloads), an interrupt and ``--resume``, view parsing."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from client_fake_server import FakeStreamServer
from omgs_client import OmgsClient, cli
from omgs_client.sources import write_video

SID = "session_0123456789abcdef"


def _rest(srv: FakeStreamServer, state: dict):
    def handler(req: httpx.Request) -> httpx.Response:
        p = req.url.path
        if p == "/v1/sessions" and req.method == "POST":
            body = json.loads(req.content)
            state["created"] = body
            srv.session(SID)
        s = srv.sessions.get(SID)
        info = {"session_id": SID, "name": state.get("created", {}).get("name"), "mode": "upload",
                "state": state.get("state", "active"), "created_at": 0.0, "window": 4,
                "next_seq": s.next_seq if s else 0, "frames_received": len(s.answers) if s else 0,
                "intrinsics": state.get("created", {}).get("intrinsics")}
        if p == "/v1/sessions" and req.method == "POST":
            return httpx.Response(201, json=info)
        if p == f"/v1/sessions/{SID}" and req.method == "GET":
            return httpx.Response(200, json=info)
        if p.endswith("/finalize"):
            state["state"] = "ready"
            state["finalized"] = state.get("finalized", 0) + 1
            return httpx.Response(200, json={**info, "state": "ready"})
        if p.endswith("/trajectory"):
            lines = [f"{seq / 30:.6f} {0.01 * seq} 0 0 0 0 0 1" for seq in sorted(s.answers) if seq > 0]
            return httpx.Response(200, text="\n".join(lines) + "\n")
        if p.endswith("/map"):
            return httpx.Response(200, content=b"ply\nformat binary_little_endian 1.0\nend_header\n" + bytes(100))
        return httpx.Response(404, json={"detail": {"code": "session_not_found", "message": "no such session"}})

    return handler


@pytest.fixture
def video(tmp_path):
    frames = [np.full((48, 64, 3), (i * 8, 80, 160), np.uint8) for i in range(20)]
    return write_video(tmp_path / "clip.avi", frames, fps=20)


def _patch_client(monkeypatch, srv, state):
    monkeypatch.setattr(cli, "_client", lambda args: OmgsClient(f"http://127.0.0.1:{srv.port}", "k",
                                                                transport=httpx.MockTransport(_rest(srv, state))))


def test_upload_streams_finalizes_and_downloads(monkeypatch, tmp_path, video, capsys):
    with FakeStreamServer(window=4, delay_s=0.002) as srv:
        state: dict = {}
        _patch_client(monkeypatch, srv, state)
        rc = cli.main(["upload", str(video), "--fps", "10", "--resize", "32", "--out", str(tmp_path / "o"), "--json"])
        cap = capsys.readouterr()
        assert rc == 0, cap.err
        res = json.loads(cap.out)
        s = srv.sessions[SID]
    assert "GUESSED" in cap.err  # no --intrinsics: the guess is stated
    assert res["intrinsics_guessed"] and res["intrinsics"]["width"] == 32 and res["intrinsics"]["height"] == 24
    assert state["created"]["intrinsics"]["width"] == 32 and state["created"]["name"] == "clip.avi"
    assert s.processed == list(range(10))  # 20 frames at 20 fps -> 10 at 10 fps
    assert res["answers"] == {"pose": 10, "skipped": 0, "error": 0} and res["done"]["next_seq"] == 10
    assert state["finalized"] == 1 and res["state"] == "ready"
    assert (tmp_path / "o" / "map.ply").read_bytes().startswith(b"ply")
    assert len((tmp_path / "o" / "trajectory.txt").read_text().splitlines()) == 9
    assert json.loads((tmp_path / "o" / "session.json").read_text())["session_id"] == SID


def test_upload_of_a_folder_skips_an_unreadable_file(monkeypatch, tmp_path, capsys):
    import cv2

    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(6):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.full((24, 32, 3), (i * 20, 80, 160), np.uint8))
    (folder / "003.png").write_bytes(b"not a png")
    with FakeStreamServer(window=4, delay_s=0.0) as srv:
        state: dict = {}
        _patch_client(monkeypatch, srv, state)
        rc = cli.main(["upload", str(folder), "--out", str(tmp_path / "o"), "--json", "--no-progress"])
        cap = capsys.readouterr()
        s = srv.sessions[SID]
    assert rc == 0, cap.err
    res = json.loads(cap.out)
    assert s.processed == list(range(5)) and res["answers"]["pose"] == 5  # the other five frames, seqs 0-4
    assert [u["index"] for u in res["unreadable_files"]] == [3] and "003.png" in res["unreadable_files"][0]["error"]
    assert "1 file(s) could not be read" in cap.err


def test_interrupt_then_resume(monkeypatch, tmp_path, video, capsys):
    real_open = cli.open_source

    class Interrupting:
        """The source, with a Ctrl-C after frame 6."""

        def __init__(self, *a, **kw):
            self.src = real_open(*a, **kw)

        def __getattr__(self, name):
            return getattr(self.src, name)

        def __iter__(self):
            for f in self.src:
                if f.index == 7:
                    raise KeyboardInterrupt
                yield f

    with FakeStreamServer(window=2, delay_s=0.01) as srv:
        state: dict = {}
        _patch_client(monkeypatch, srv, state)
        monkeypatch.setattr(cli, "open_source", Interrupting)
        argv = ["upload", str(video), "--out", str(tmp_path / "o"), "--no-progress"]
        assert cli.main(argv) == cli.EXIT_INTERRUPTED
        err = capsys.readouterr().err
        assert f"--resume {SID}" in err and "interrupted" in err and "finalized" not in state
        answered_before = srv.sessions[SID].next_seq
        assert 1 <= answered_before <= 7
        monkeypatch.setattr(cli, "open_source", real_open)
        assert cli.main([*argv, "--resume", SID, "--json"]) == 0
        cap = capsys.readouterr()
        res = json.loads(cap.out)
        s = srv.sessions[SID]
    assert f"going on from frame {answered_before}" in cap.err
    assert sorted(s.processed) == list(range(20)) and len(s.processed) == 20  # nothing lost, nothing twice
    assert res["done"]["next_seq"] == 20 and state["finalized"] == 1


def test_resume_command_replaces_an_old_resume():
    cmd = cli._resume_command(["upload", "v.mp4", "--resume", "old", "--fps", "5", "--api-key", "secret"], "new")
    assert cmd == "omgs-client upload v.mp4 --fps 5 --resume new"
    assert cli._resume_command(["--api-key=s", "upload", "a b.mp4"], "x") == "omgs-client upload 'a b.mp4' --resume x"
    # a dash-led id (older servers made them) is joined by '=', and the command parses back to it
    legacy = cli._resume_command(["upload", "v.mp4"], "-Xy0123456789abcdef")
    assert legacy == "omgs-client upload v.mp4 --resume=-Xy0123456789abcdef"
    assert cli.build_parser().parse_args(legacy.split()[1:]).resume == "-Xy0123456789abcdef"
    assert cli.build_parser().parse_args(["status", "--", "-Xy0123456789abcdef"]).session == "-Xy0123456789abcdef"


def test_view_parsing(tmp_path):
    T = np.arange(16, dtype=float)
    assert np.array_equal(cli.resolve_view(None, "s", ",".join(map(str, T))), T.reshape(4, 4))
    f = tmp_path / "pose.txt"
    f.write_text("\n".join(" ".join(map(str, row)) for row in T.reshape(4, 4)))
    assert np.array_equal(cli.resolve_view(None, "s", str(f)), T.reshape(4, 4))
    with pytest.raises(cli.CliError, match="16 numbers"):
        cli.resolve_view(None, "s", "1,2,3")


def test_errors_are_reported_with_code(monkeypatch, capsys):
    with FakeStreamServer() as srv:
        _patch_client(monkeypatch, srv, {})
        assert cli.main(["status", "nope_nope_nope_nope", "--json"]) == cli.EXIT_ERROR
    cap = capsys.readouterr()
    assert json.loads(cap.out)["error"] == {"code": "session_not_found", "message": "no such session", "status": 404}
    assert "no such session" in cap.err
    assert cli.main(["query", "s", "--json"]) == cli.EXIT_ERROR  # neither text nor --point
    assert json.loads(capsys.readouterr().out)["error"]["code"] == "usage"


def test_config_overrides(tmp_path):
    f = tmp_path / "cfg.yaml"
    f.write_text("mapping:\n  final_iterations: 10\n")
    got = cli._load_config(str(f), ["mapping.iterations_per_keyframe=5", "tracking.frontend=classical"])
    assert got == {"mapping": {"final_iterations": 10, "iterations_per_keyframe": 5},
                   "tracking": {"frontend": "classical"}}
    assert cli._load_config(None, []) is None
    assert cli._load_config('{"system": {"synchronous": true}}') == {"system": {"synchronous": True}}
    with pytest.raises(cli.CliError):
        cli._load_config(None, ["novalue"])
