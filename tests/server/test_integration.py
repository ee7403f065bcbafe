"""Integration: a real ``omgs-server`` process (CPU mode, real SlamSystem) on a free loopback port, driven with plain
httpx and websockets (not the SDK): stream a synthetic sequence, render, query, export, finalize, bad input, and a
kill -9 in the middle of a stream followed by a restart and a reconnect; each with the engine in the server process
(``--engine local``) and in Ray actors on a loopback cluster (``--engine ray``)."""

from __future__ import annotations

import io
import math
import os
import re
import time

import cv2
import httpx
import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from omgs_engine.lie import pose_from_tum, so3_log

from .live_server import ServerProcess

KEY = "integration-key"
W, H, N = 160, 120, 30
# keeps CPU mapping cheap: few Gaussians, few iterations
CHEAP = {"mapping": {"iterations_per_keyframe": 2, "final_iterations": 2, "pixel_stride": 4},
         "semantics": {"sample_pixels": 256}}


@pytest.fixture(scope="module")
def frames():
    from omgs_engine.datasets.synthetic import render_sequence

    out = []
    for f in render_sequence(0, frames=N, width=W, height=H):
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        assert ok
        out.append((f.timestamp, buf.tobytes()))
    K = f.intrinsics
    return out, {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height}


def _tum_poses(text: str) -> dict[float, np.ndarray]:
    """A TUM trajectory's lines (t tx ty tz qx qy qz qw) as {timestamp: [4, 4] T_wc}."""
    out = {}
    for line in text.strip().splitlines():
        if line.strip() and not line.startswith("#"):
            v = [float(x) for x in line.split()]
            out[v[0]] = pose_from_tum(np.array(v[1:4]), np.array(v[4:8]))
    return out


def _msg(seq: int, ts: float, image: bytes, **extra) -> bytes:
    return msgpack.packb({"type": "frame", "seq": seq, "timestamp": ts, "image": image, **extra}, use_bin_type=True)


def _create(srv: ServerProcess, K: dict, **body) -> str:
    r = httpx.post(srv.url + "/v1/sessions", json={"intrinsics": K, "config": CHEAP, **body}, headers=srv.headers,
                   timeout=60)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def _stream(srv: ServerProcess, sid: str, messages: list[tuple[int, bytes]], end: bool = True,
            stop_after: int | None = None, on_stop=None):
    """Send with the announced window; returns (hello, answers in arrival order, done or None).

    ``stop_after``: once that many answers arrived, call ``on_stop()`` (e.g. kill -9 the server) and return."""
    answers: list[dict] = []
    done = None
    with connect(f"{srv.ws_url}/v1/sessions/{sid}/stream", additional_headers=srv.headers, max_size=None,
                 open_timeout=30, close_timeout=5) as ws:
        hello = msgpack.unpackb(ws.recv(timeout=30))
        assert hello["type"] == "hello"
        window = hello["window"]
        pending = 0
        i = 0
        try:
            while i < len(messages) or pending:
                while i < len(messages) and pending < window:
                    ws.send(messages[i][1])
                    i += 1
                    pending += 1
                m = msgpack.unpackb(ws.recv(timeout=120))
                answers.append(m)
                pending -= 1
                if stop_after is not None and len(answers) >= stop_after:
                    on_stop()
                    return hello, answers, None
            if end:
                ws.send(msgpack.packb({"type": "end"}))
                while True:
                    m = msgpack.unpackb(ws.recv(timeout=120))
                    if m["type"] == "done":
                        done = m
                        break
                    answers.append(m)
        except Exception:
            if on_stop is None:
                raise
    return hello, answers, done


def engine_env(request, engine: str) -> dict[str, str]:
    """The server's environment for ``--engine local`` or ``--engine ray`` (on the test run's loopback cluster)."""
    if engine == "local":
        return {}
    return {"OMGS_ENGINE": "ray", "OMGS_RAY_ADDRESS": request.getfixturevalue("ray_cluster"),
            "OMGS_RAY_NUM_CPUS": "0.25"}


@pytest.fixture(scope="module", params=["local", "ray"])
def server(request, tmp_path_factory):
    d = tmp_path_factory.mktemp("omgs")
    srv = ServerProcess(d / "data", KEY, env={"OMGS_MAX_MESSAGE_BYTES": "300000", "OMGS_MAX_IMAGE_SIDE": "1024",
                                              **engine_env(request, request.param)})
    srv.start(timeout=180)
    yield srv
    srv.stop()


def test_stream_render_query_export_finalize(server, frames):
    seq_frames, K = frames
    sid = _create(server, K, name="synthetic")
    from plyfile import PlyData

    # before any frame the map is empty: still a valid PLY (was a 500: the export could not shape 0 rows)
    r = httpx.get(f"{server.url}/v1/sessions/{sid}/map?format=ply", headers=server.headers, timeout=60)
    assert r.status_code == 200, r.text
    assert PlyData.read(io.BytesIO(r.content))["vertex"].count == 0
    hello, answers, done = _stream(server, sid, [(i, _msg(i, ts, img)) for i, (ts, img) in enumerate(seq_frames)])
    assert hello["next_seq"] == 0
    assert [a["seq"] for a in answers] == list(range(N)), "exactly one answer per seq, in order"
    assert all(a["type"] == "pose" for a in answers), [a for a in answers if a["type"] != "pose"][:3]
    posed = [a for a in answers if a["T_wc"] is not None and not a.get("provisional")]  # tracked, not provisional
    assert len(posed) >= N // 2, "the CPU frontend tracks the synthetic sequence"
    for a in posed:
        T = np.array(a["T_wc"]).reshape(4, 4)
        assert np.allclose(T[3], [0, 0, 0, 1]) and abs(np.linalg.det(T[:3, :3]) - 1) < 1e-3
    assert done["frames_received"] == N and done["frames_tracked"] == len(posed) and done["next_seq"] == N

    h = server.headers
    info = httpx.get(f"{server.url}/v1/sessions/{sid}", headers=h).json()
    assert info["state"] == "active" and info["frames_tracked"] == len(posed) and info["keyframes"] >= 1
    lag = info["map_lag"]  # how far the map is behind the tracker, from the engine
    assert lag["keyframes_made"] == info["keyframes"] and 0 <= lag["keyframes_inserted"] <= lag["keyframes_made"]
    growth = info["map_growth"]  # how the map grows: what the keyframes seeded, left out, and the budget pruned
    assert growth["max_gaussians"] > 0 and growth["budget_pruned"] == 0
    assert growth["seeded"] > 0 and growth["last_keyframe"]["candidates"] >= growth["last_keyframe"]["explained"]
    T_last = posed[-1]["T_wc"]
    for output, channels in (("rgb", 3), ("depth", 1), ("features", 3)):
        r = httpx.post(f"{server.url}/v1/sessions/{sid}/render", headers=h, timeout=120,
                       json={"T_wc": T_last, "width": W, "height": H, "output": output})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text
        img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape[:2] == (H, W) and (img.ndim == 2) == (channels == 1)
        if output == "depth":
            assert img.dtype == np.uint16 and (img > 0).mean() > 0.2, "the map covers the last view"
            ys, xs = np.nonzero(img)
            near = np.argmin((xs - W / 2) ** 2 + (ys - H / 2) ** 2)
            px, py = int(xs[near]), int(ys[near])  # a pixel the map covers, for the point query
        if output == "rgb":
            assert img.std() > 5, "not a blank render"
    r = httpx.post(f"{server.url}/v1/sessions/{sid}/render", headers=h, timeout=60,
                   json={"T_wc": T_last, "width": W, "height": H, "output": "relevancy", "text": "chair"})
    assert r.status_code == 409 and r.json()["detail"]["code"] == "text_queries_unavailable"

    traj = httpx.get(f"{server.url}/v1/sessions/{sid}/trajectory?format=tum", headers=h).text.strip().splitlines()
    # every posed frame is there (frames answered while initialising may get their pose afterwards)
    assert len(posed) <= len(traj) <= N and all(len(line.split()) == 8 for line in traj)
    stamps = {round(float(line.split()[0]), 6) for line in traj}
    assert {round(a["timestamp"], 6) for a in posed} <= stamps

    r = httpx.post(f"{server.url}/v1/sessions/{sid}/finalize", headers=h, timeout=600)
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "ready"

    # semantic features are trained by the mapper; after finalize the queues are drained
    r = httpx.post(f"{server.url}/v1/sessions/{sid}/query", headers=h, timeout=120,
                   json={"point": {"T_wc": T_last, "x": px, "y": py, "scale": 3},  # coarsest level
                         "view": {"T_wc": T_last, "width": W, "height": H}})
    assert r.status_code == 200, r.text
    q = r.json()
    assert q["count"] > 0 and len(q["centroid"]) == 3 and q["mask_width"] == W and q["mask_pixels"] > 0
    assert all(lo <= c <= hi for lo, c, hi in zip(q["bbox_min"], q["centroid"], q["bbox_max"]))
    r = httpx.post(f"{server.url}/v1/sessions/{sid}/query", headers=h, json={"text": "chair"}, timeout=60)
    assert r.status_code == 409 and r.json()["detail"]["code"] == "text_queries_unavailable"

    r = httpx.get(f"{server.url}/v1/sessions/{sid}/map?format=ply", headers=h, timeout=120)
    assert r.status_code == 200, r.text
    ply = PlyData.read(io.BytesIO(r.content))
    v = ply["vertex"]
    names = {p.name for p in v.properties}
    assert {"x", "y", "z", "opacity", "scale_0", "rot_0", "f_dc_0"} <= names
    assert v.count == r_gaussians(server, sid) and v.count > 0
    assert np.isfinite(np.asarray(v["x"])).all()

    metrics = httpx.get(server.url + "/metrics", headers=h).text
    assert 'omgs_frames_total{kind="pose"} 30.0' in metrics
    assert "omgs_pose_latency_seconds_bucket" in metrics and "omgs_gaussians{" in metrics


def r_gaussians(server, sid) -> int:
    return httpx.get(f"{server.url}/v1/sessions/{sid}", headers=server.headers).json()["gaussians"]


def test_bad_input_keeps_the_session_alive(server, frames):
    seq_frames, K = frames
    sid = _create(server, K)
    good = [img for _, img in seq_frames]
    ok = cv2.imencode(".png", np.zeros((1100, 1100, 3), np.uint8))[1].tobytes()  # 1100 px > 1024 limit
    cases = [
        (0, _msg(0, 0.0, good[0]), "pose"),
        (1, _msg(1, 0.1, b"\xff\xd8\xff\xdb corrupt jpeg"), "corrupt_image"),
        (2, _msg(2, 0.2, good[1], intrinsics=[0.0, K["fy"], K["cx"], K["cy"]]), "invalid_intrinsics"),
        (3, _msg(3, 0.3, good[1], intrinsics=[-1.0, K["fy"], K["cx"], K["cy"]]), "invalid_intrinsics"),
        (4, _msg(4, 0.4, good[1], intrinsics=[math.nan, K["fy"], K["cx"], K["cy"]]), "invalid_intrinsics"),
        (5, msgpack.packb({"type": "frame", "seq": 5, "image": good[1]}), "bad_message"),  # no timestamp
        (6, msgpack.packb({"type": "frame", "seq": 6, "timestamp": 0.6, "image": "text"}), "bad_message"),
        (7, _msg(7, 0.7, ok), "resolution_too_large"),
        (8, _msg(8, 0.8, b"\0" * 400_000), "message_too_large"),
        (None, b"\x93\x01", "bad_message"),  # msgpack, but not a map
        (None, b"\xc1", "bad_message"),  # not msgpack
        (9, _msg(9, 0.9, good[1]), "pose"),
        (10, _msg(10, 1.0, good[2]), "pose"),
    ]
    hello, answers, done = _stream(server, sid, [(s or -1, m) for s, m, _ in cases])
    got = [(a.get("seq"), a["type"] if a["type"] == "pose" else a["code"]) for a in answers]
    assert sorted(got, key=str) == sorted([(s, c) for s, _, c in cases], key=str)
    assert done["frames_rejected"] == 8 and done["next_seq"] == 11
    # a reconnect resending answered seqs gets the stored answers again; a gap seq below the highest is refused
    first = {a["seq"]: a for a in answers if a.get("seq") is not None}
    _, again, done2 = _stream(server, sid, [(9, _msg(9, 0.9, good[1])), (4, _msg(4, 0.4, good[1]))])
    assert again == [first[9], first[4]]
    assert done2["frames_received"] == done["frames_received"]
    assert httpx.get(f"{server.url}/v1/sessions/{sid}", headers=server.headers).json()["state"] == "active"
    # render limits and a bad pose over REST
    r = httpx.post(f"{server.url}/v1/sessions/{sid}/render", headers=server.headers,
                   json={"T_wc": [1.0] * 16, "width": W, "height": H})
    assert r.status_code == 422 and r.json()["detail"]["code"] == "invalid_pose"
    r = httpx.post(f"{server.url}/v1/sessions/{sid}/render", headers=server.headers,
                   json={"T_wc": np.eye(4).ravel().tolist(), "width": 100000, "height": H})
    assert r.status_code == 422 and r.json()["detail"]["code"] == "render_too_large"
    # no key, wrong key
    assert httpx.get(f"{server.url}/v1/sessions/{sid}").status_code == 401
    r = httpx.get(f"{server.url}/v1/sessions/{sid}", headers={"Authorization": "Bearer other"})
    assert r.status_code == 401 and r.json()["detail"]["code"] == "unauthorized"


def test_a_session_that_estimates_its_focal_length_reports_it(server, frames):
    """A session created with ``system.estimate_focal`` (an uncalibrated camera) holds its first frames back,
    answers them once the estimate is made, and its status says what was estimated (or why it fell back)."""
    seq_frames, K = frames
    guess = {**K, "fx": 1.3 * K["fx"], "fy": 1.3 * K["fx"]}
    sid = _create(server, guess, config={**CHEAP, "system": {"estimate_focal": True, "focal_frames": 20,
                                                              "focal_max_rel_std": 0.5}})
    _, answers, _ = _stream(server, sid, [(i, _msg(i, ts, img)) for i, (ts, img) in enumerate(seq_frames)],
                            end=False)
    assert sorted(a["seq"] for a in answers) == list(range(N))
    est = httpx.get(f"{server.url}/v1/sessions/{sid}", headers=server.headers).json()["intrinsics_estimate"]
    assert est["state"] == "estimated" and est["frames"] == 20 and est["given_fx"] == pytest.approx(guess["fx"])
    assert 0 < est["f"] < guess["fx"] and est["rel_std"] > 0
    plain = _create(server, K)
    assert httpx.get(f"{server.url}/v1/sessions/{plain}", headers=server.headers).json()["intrinsics_estimate"] is None


# with --engine ray this passes too (the restarted server makes new actors: 110 s on the 2-core CI machine), so it is
# left to OMGS_RAY_RESTART_TEST=1 to keep CI short; the engine's own loss under ray is tests/server/test_ray.py's
_RAY_RESTART = pytest.mark.skipif(os.environ.get("OMGS_RAY_RESTART_TEST") != "1",
                                  reason="server restart with --engine ray: set OMGS_RAY_RESTART_TEST=1 (~2 min)")


@pytest.mark.parametrize("engine", ["local", pytest.param("ray", marks=_RAY_RESTART)])
def test_kill9_restart_reconnect_nothing_acknowledged_is_lost(request, engine, tmp_path, frames):
    seq_frames, K = frames
    srv = ServerProcess(tmp_path / "data", KEY, env={"OMGS_CHECKPOINT_EVERY": "8", "OMGS_UPLOAD_WINDOW": "4",
                                                     **engine_env(request, engine)})
    srv.start(timeout=180)
    try:
        # synchronous mapping: the engine is idle between frames, so checkpoints are not postponed and the restore
        # below really is "last checkpoint + replay of the frames after it"
        sid = _create(srv, K, config={**CHEAP, "system": {"synchronous": True}})
        msgs = [(i, _msg(i, ts, img)) for i, (ts, img) in enumerate(seq_frames)]
        _, acked, _ = _stream(srv, sid, msgs, stop_after=18, on_stop=srv.kill9)
        assert srv.proc is None and [a["seq"] for a in acked] == list(range(18))

        srv.start(timeout=180)  # same data dir, same port
        listed = httpx.get(srv.url + "/v1/sessions", headers=srv.headers).json()["sessions"]
        assert [s["session_id"] for s in listed] == [sid]
        info = listed[0]
        assert info["next_seq"] >= 18, "every acknowledged frame is stored"
        for _ in range(600):
            if httpx.get(f"{srv.url}/v1/sessions/{sid}", headers=srv.headers).json()["state"] != "restoring":
                break
            time.sleep(0.1)
        m = re.search(r"restored: checkpoint at frame (\d+), (\d+) frames replayed", srv.log())
        assert m and int(m.group(1)) >= 8 and int(m.group(1)) + int(m.group(2)) >= 18, srv.log()[-3000:]
        # the restored session holds the poses it acknowledged: frames up to the checkpoint come back from it, the
        # replayed ones are tracked again from the same state
        restored = _tum_poses(httpx.get(f"{srv.url}/v1/sessions/{sid}/trajectory", headers=srv.headers).text)
        errs = []
        for a in acked:  # provisional poses (rotation-only, while initialising) are refined later, not restored as sent
            if a["type"] == "pose" and a["T_wc"] is not None and not a.get("provisional"):
                T_ack = np.asarray(a["T_wc"], dtype=np.float64).reshape(4, 4)
                ts = min(restored, key=lambda t: abs(t - a["timestamp"]))
                assert abs(ts - a["timestamp"]) < 1e-4, (a["seq"], a["timestamp"])
                T = restored[ts]
                errs.append((a["seq"], float(np.linalg.norm(T[:3, 3] - T_ack[:3, 3])),
                             float(np.degrees(np.linalg.norm(so3_log(T[:3, :3] @ T_ack[:3, :3].T))))))
        start = int(m.group(1))  # frames before it come from the checkpoint, the others were replayed
        assert len(errs) >= 8, errs  # the frames after initialisation
        for seq, dt, da in errs:  # measured 2026-12-19: 1e-10 from the checkpoint, up to 2.3 mm / 0.09 deg replayed
            assert (dt < 1e-6 and da < 1e-4) if seq < start else (dt < 0.01 and da < 0.5), (seq, start, dt, da)
        resume = 18  # the client goes on from its own next unacknowledged seq; the server may have answered more
        hello, answers, done = _stream(srv, sid, msgs[resume:])
        assert hello["next_seq"] == info["next_seq"]
        assert [a["seq"] for a in answers] == list(range(resume, N))
        assert all(a["type"] == "pose" for a in answers)
        assert done["frames_received"] == N and done["next_seq"] == N

        # every acknowledged answer is still there: resending those seqs gives the identical stored answers
        _, again, _ = _stream(srv, sid, msgs[:18])
        assert again == acked
        traj = httpx.get(f"{srv.url}/v1/sessions/{sid}/trajectory", headers=srv.headers).text.strip().splitlines()
        posed = [a for a in acked + answers if a["type"] == "pose" and a["T_wc"] is not None]
        assert len(traj) >= len(posed) - 2  # replay re-tracks the same frames (the classical frontend may re-init)
        r = httpx.post(f"{srv.url}/v1/sessions/{sid}/finalize", headers=srv.headers, timeout=600)
        assert r.status_code == 200 and r.json()["state"] == "ready", r.text
    finally:
        srv.stop()
