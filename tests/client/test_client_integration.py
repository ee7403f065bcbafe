"""The SDK and the CLI against a real ``omgs-server`` process in CPU mode (embedded default) on loopback.

One server for the module; a 30-frame 160x120 synthetic video written by the test. Covered: CLI upload (stream,
finalize, download), sessions / status, point and text queries, render, export; a network cut in the middle of a
stream (a loopback proxy resets the TCP link) loses nothing and answers nothing twice; Ctrl-C on an upload leaves
the session resumable and ``--resume`` finishes it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from client_live_server import API_KEY, CuttableProxy
from omgs_client import FrameStreamer, OmgsClient, TextQueriesUnavailable, open_source
from omgs_client.cli import main as cli_main

N_FRAMES, W, H = 30, 160, 120
# The embedded default engine with small optimisation budgets: the full defaults (300 final iterations) take minutes
# on a shared CPU, and these tests are about the client, not map quality.
FAST = {"mapping": {"iterations_per_keyframe": 3, "final_iterations": 3}}
FAST_SETS = [a for k, v in FAST["mapping"].items() for a in ("--set", f"mapping.{k}={v}")]


@pytest.fixture
def env(server, monkeypatch):
    monkeypatch.setenv("OMGS_SERVER", server.url)
    monkeypatch.setenv("OMGS_API_KEY", API_KEY)
    return server


def _cli_json(capsys, argv: list[str]) -> tuple[int, dict]:
    try:
        rc = cli_main([*argv, "--json"])
    except SystemExit as e:  # argparse refusing the arguments: say what it printed (seen intermittently in CI runs)
        captured = capsys.readouterr()
        pytest.fail(f"omgs-client {argv} exited {e.code}: {captured.err[-2000:]} {captured.out[-500:]}")
    out = capsys.readouterr().out
    return rc, json.loads(out)


@pytest.fixture(scope="module")
def uploaded(server, video, tmp_path_factory):
    """One CLI upload of the video; its JSON summary and output folder."""
    out = tmp_path_factory.mktemp("upload")
    path, yaml = video
    proc = subprocess.run([str(Path(sys.executable).with_name("omgs-client")), "upload", str(path), "--intrinsics",
                           str(yaml), "--out", str(out), "--server", server.url, "--api-key", API_KEY, "--json",
                           *FAST_SETS],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:] + server.log_tail()
    return json.loads(proc.stdout), out, proc.stderr


def test_cli_upload_streams_finalizes_and_downloads(uploaded):
    res, out, stderr = uploaded
    assert "read from" in stderr and "GUESSED" not in stderr  # the intrinsics came from the file
    assert res["answers"]["pose"] + res["answers"]["skipped"] + res["answers"]["error"] == N_FRAMES
    assert res["answers"]["error"] == 0 and res["answers"]["skipped"] == 0  # upload mode skips nothing
    assert res["done"]["frames_received"] == N_FRAMES and res["done"]["next_seq"] == N_FRAMES
    assert res["state"] == "ready" and res["keyframes"] >= 1 and res["gaussians"] > 0
    traj = (out / "trajectory.txt").read_text().split("\n")
    rows = [r.split() for r in traj if r.strip() and not r.startswith("#")]
    assert 1 <= len(rows) <= N_FRAMES and all(len(r) == 8 for r in rows)
    ply = (out / "map.ply").read_bytes()
    assert ply.startswith(b"ply\n") and b"element vertex" in ply[:2000]
    assert json.loads((out / "session.json").read_text())["session_id"] == res["session_id"]


def test_sessions_and_status(uploaded, env, capsys):
    sid = uploaded[0]["session_id"]
    rc, data = _cli_json(capsys, ["sessions"])
    assert rc == 0 and sid in [s["session_id"] for s in data["sessions"]]
    rc, data = _cli_json(capsys, ["status", sid])
    assert rc == 0 and data["state"] == "ready" and data["next_seq"] == N_FRAMES
    rc, data = _cli_json(capsys, ["status"])
    assert rc == 0 and data["status"] == "ok" and data["device"] == "cpu"
    rc, data = _cli_json(capsys, ["status", "no_such_session_0000"])
    assert rc == 1 and data["error"]["code"] == "session_not_found" and data["error"]["status"] == 404


def test_query_render_export(uploaded, env, capsys, tmp_path):
    sid = uploaded[0]["session_id"]
    mask = tmp_path / "mask.png"
    with OmgsClient(env.url, API_KEY) as c:  # a pixel the map covers in the last view, nearest the centre
        depth = c.render(sid, c.trajectory(sid).matrices()[-1], W, H, output="depth")
    ys, xs = np.nonzero(depth)
    i = int(np.argmin((xs - W / 2) ** 2 + (ys - H / 2) ** 2))
    rc, data = _cli_json(capsys, ["query", sid, "--point", f"{xs[i]},{ys[i]}", "--scale", "3", "--view", "last",
                                  "--out", str(mask)])
    assert rc == 0, data
    m = cv2.imread(str(mask), cv2.IMREAD_UNCHANGED)
    assert m.shape == (H, W) and data["mask_size"] == [W, H]
    assert data["count"] > 0 and (m > 127).sum() == data["mask_pixels"] > 0
    # the CPU default has no image-text model: a text query is a clear, typed refusal
    rc, data = _cli_json(capsys, ["query", sid, "a red chair", "--out", str(tmp_path / "t.png")])
    assert rc == 1 and data["error"]["code"] == "text_queries_unavailable"
    with OmgsClient(env.url, API_KEY) as c:
        with pytest.raises(TextQueriesUnavailable):
            c.query_text(sid, "a red chair")
    for output, shape, dtype in (("rgb", (H, W, 3), np.uint8), ("depth", (H, W), np.uint16)):
        png = tmp_path / f"{output}.png"
        rc, data = _cli_json(capsys, ["render", sid, "--view", "frame:0", "--output", output, "--out", str(png)])
        assert rc == 0, data
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        assert img.shape == shape and img.dtype == dtype and img.max() > 0
    rc, data = _cli_json(capsys, ["export", sid, "--out", str(tmp_path / "m.ply"), "--trajectory",
                                  str(tmp_path / "t.txt")])
    assert rc == 0 and (tmp_path / "m.ply").read_bytes()[:4] == b"ply\n" and data["map_bytes"] > 1000
    assert (tmp_path / "t.txt").read_text() == (uploaded[1] / "trajectory.txt").read_text()


def test_network_cut_mid_stream_loses_nothing(server, video):
    """The SDK streams through a loopback proxy that resets the TCP link twice mid-stream."""
    path, yaml = video
    src = open_source(path, intrinsics=yaml)
    proxy = CuttableProxy(server.port)
    try:
        with OmgsClient(server.url, API_KEY) as c:
            sid = c.create_session(name="cut", intrinsics=src.intrinsics, config=FAST).session_id
        answers = []
        with FrameStreamer(f"ws://127.0.0.1:{proxy.port}/v1/sessions/{sid}/stream", api_key=API_KEY,
                           backoff=(0.05, 0.5)) as st:
            for f in src:
                st.send(f.image, f.timestamp)
                answers += st.poll_answers()
                if f.index in (10, 20):
                    proxy.cut()
            st.send_end()
            answers += list(st.answers(timeout=120))
            done = st.done
        cuts, accepted = proxy.cuts, proxy.accepted
    finally:
        proxy.close()
    assert cuts == 2 and accepted >= 3 and st.stats.reconnects >= 2
    seqs = [a.seq for a in answers]
    assert sorted(seqs) == list(range(N_FRAMES)) and len(seqs) == N_FRAMES  # none lost, none twice
    assert all(a.kind == "pose" for a in answers)
    assert done.frames_received == N_FRAMES and done.next_seq == N_FRAMES
    with OmgsClient(server.url, API_KEY) as c:
        info = c.get_session(sid)
        assert info.frames_received == N_FRAMES and info.next_seq == N_FRAMES
        c.delete_session(sid)


def test_ctrl_c_leaves_session_resumable(server, video, tmp_path):
    path, yaml = video
    exe = str(Path(sys.executable).with_name("omgs-client"))
    base = [exe, "upload", str(path), "--intrinsics", str(yaml), "--out", str(tmp_path / "out"), "--no-progress",
            "--server", server.url, "--api-key", API_KEY, *FAST_SETS]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(base, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    try:
        sid = None
        deadline = time.monotonic() + 120
        with OmgsClient(server.url, API_KEY) as c:
            while time.monotonic() < deadline:  # wait until the session exists and has answered a few frames
                mine = [s for s in c.list_sessions() if s.name == path.name and s.state == "active"]
                if mine and mine[-1].frames_received >= 3:
                    sid = mine[-1].session_id
                    break
                time.sleep(0.05)
        assert sid is not None
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    if proc.returncode == 0:
        pytest.skip("the upload finished before the interrupt arrived")
    assert proc.returncode == 130, err
    assert f"--resume {sid}" in err
    with OmgsClient(server.url, API_KEY) as c:
        before = c.get_session(sid)
    assert before.state == "active" and 3 <= before.next_seq < N_FRAMES
    done = subprocess.run([*base, "--resume", sid, "--json"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    res = json.loads(done.stdout)
    resumed_from = int(re.search(r"going on from frame (\d+)", done.stderr).group(1))
    assert resumed_from >= before.next_seq  # in-flight frames the server finished after the interrupt count too
    assert res["session_id"] == sid and res["done"]["frames_received"] == N_FRAMES and res["state"] == "ready"
    assert res["done"]["next_seq"] == N_FRAMES
