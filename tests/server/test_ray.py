"""``omgs-server --engine ray`` on a real one-node Ray cluster on loopback (2 CPUs, no GPU): each session's engine in
its own actor; an actor killed mid-stream (``ray.kill``, and its worker process with SIGKILL) costs nothing
acknowledged; a GPU request on this CPU-only cluster is refused at create time, fast.

The server is a real ``omgs-server`` process (a Ray driver of its own); this test process is another driver of the
same cluster, so it can find the engine actors by name and kill them."""

from __future__ import annotations

import os
import re
import signal
import threading
import time

import httpx
import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from .live_server import ServerProcess
from .test_integration import CHEAP, KEY, _create, _msg, frames  # noqa: F401  (frames: a fixture)

SYNC = {**CHEAP, "system": {"synchronous": True}}  # deterministic: a restored engine answers as the first did
N = 20  # frames of the synthetic sequence streamed here (checkpoints every 8: a kill lands after one)


@pytest.fixture(scope="module")
def ray_server(tmp_path_factory, ray_cluster):
    d = tmp_path_factory.mktemp("omgs-ray")
    srv = ServerProcess(d / "data", KEY, env={"OMGS_ENGINE": "ray", "OMGS_RAY_ADDRESS": ray_cluster,
                                              "OMGS_RAY_NUM_CPUS": "0.25", "OMGS_CHECKPOINT_EVERY": "8",
                                              "OMGS_UPLOAD_WINDOW": "4", "OMGS_FSYNC": "false"})
    srv.start(timeout=180)
    yield srv
    srv.stop()


def full_log(srv: ServerProcess) -> str:
    return srv.log_path.read_text(errors="replace")


def engine_actor(sid: str):
    """The live Ray actor holding session ``sid``'s engine (waits for it: a restore makes a new one)."""
    import ray

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        for a in ray.util.list_named_actors(all_namespaces=True):
            if a["name"].startswith(f"omgs-engine-{sid[:16]}-"):
                try:
                    h = ray.get_actor(a["name"], namespace=a["namespace"])
                    return h, ray.get(h.ready.remote(), timeout=30)["pid"]
                except Exception:  # the dead one, not yet unlisted
                    continue
        time.sleep(0.2)
    raise AssertionError(f"no engine actor for session {sid}")


def stream(srv: ServerProcess, sid: str, messages: list[bytes], on_answer=None) -> list[dict]:
    """Send with the announced window, ``end``, and return every answer (arrival order); ``on_answer(n)`` after the
    n-th answer (e.g. kill the engine)."""
    answers: list[dict] = []
    with connect(f"{srv.ws_url}/v1/sessions/{sid}/stream", additional_headers=srv.headers, max_size=None,
                 open_timeout=30, close_timeout=5) as ws:
        hello = msgpack.unpackb(ws.recv(timeout=30))
        i = pending = 0
        while i < len(messages) or pending:
            while i < len(messages) and pending < hello["window"]:
                ws.send(messages[i])
                i, pending = i + 1, pending + 1
            answers.append(msgpack.unpackb(ws.recv(timeout=300)))
            pending -= 1
            if on_answer is not None:
                on_answer(len(answers))
        ws.send(msgpack.packb({"type": "end"}))
        while (m := msgpack.unpackb(ws.recv(timeout=300)))["type"] != "done":
            answers.append(m)
    return answers


def poses(answers: list[dict]) -> dict[int, np.ndarray | None]:
    return {a["seq"]: None if a["T_wc"] is None else np.array(a["T_wc"]) for a in answers}


def check_trajectory(srv: ServerProcess, sid: str, answers: list[dict]) -> None:
    traj = httpx.get(f"{srv.url}/v1/sessions/{sid}/trajectory", headers=srv.headers, timeout=60).text.split("\n")
    stamps = {round(float(line.split()[0]), 6) for line in traj if line}
    acked = {round(a["timestamp"], 6) for a in answers if a["T_wc"] is not None}
    assert acked <= stamps, f"acknowledged poses missing from the trajectory: {sorted(acked - stamps)[:5]}"


def test_two_sessions_on_two_actors_one_killed_mid_stream(ray_server, frames):  # noqa: F811
    seq_frames, K = frames
    msgs = [_msg(i, ts, img) for i, (ts, img) in enumerate(seq_frames[:N])]
    a, b = _create(ray_server, K, config=SYNC), _create(ray_server, K, config=SYNC)
    (actor_a, pid_a), (_, pid_b) = engine_actor(a), engine_actor(b)
    assert pid_a != pid_b, "each session has its own actor"

    import ray

    killed = threading.Event()

    def kill_a(n: int) -> None:
        if n == 10 and not killed.is_set():
            ray.kill(actor_a, no_restart=True)
            killed.set()

    out: dict[str, list[dict]] = {}
    errors: list[BaseException] = []

    def run(sid, hook=None):
        try:
            out[sid] = stream(ray_server, sid, msgs, hook)
        except BaseException as exc:  # noqa: BLE001  (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(a, kill_a)), threading.Thread(target=run, args=(b,))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    assert not errors, errors
    assert killed.is_set()
    for sid in (a, b):
        assert [m["seq"] for m in out[sid]] == list(range(N)), "every frame answered exactly once, in order"
        assert all(m["type"] == "pose" for m in out[sid]), [m for m in out[sid] if m["type"] != "pose"][:3]
    # synchronous mode: the session that lost its engine answered exactly what the untouched one did
    pa, pb = poses(out[a]), poses(out[b])
    for s in range(N):
        assert (pa[s] is None) == (pb[s] is None) and (pa[s] is None or np.allclose(pa[s], pb[s], atol=1e-6)), s
    check_trajectory(ray_server, a, out[a])
    _, pid_new = engine_actor(a)
    assert pid_new not in (pid_a, pid_b), "a new actor holds the restored engine"
    assert f"session {a}: engine restored after its loss" in full_log(ray_server)

    # resending acknowledged seqs gives the stored answers, identical
    again = stream(ray_server, a, msgs[:10])
    assert again == out[a][:10]
    for sid in (a, b):
        assert httpx.delete(f"{ray_server.url}/v1/sessions/{sid}", headers=ray_server.headers).status_code == 204


def test_worker_process_sigkill_mid_stream_then_status_restoring(ray_server, frames):  # noqa: F811
    seq_frames, K = frames
    msgs = [_msg(i, ts, img) for i, (ts, img) in enumerate(seq_frames[:N])]
    sid = _create(ray_server, K, config=SYNC)
    _, pid = engine_actor(sid)

    def kill(n: int) -> None:
        if n == 6:
            os.kill(pid, signal.SIGKILL)

    answers = stream(ray_server, sid, msgs[:12], kill)
    assert [m["seq"] for m in answers] == list(range(12)) and all(m["type"] == "pose" for m in answers)
    check_trajectory(ray_server, sid, answers)

    # an idle session whose worker dies: the next status says restoring, then it is active again and goes on
    _, pid = engine_actor(sid)
    os.kill(pid, signal.SIGKILL)
    url = f"{ray_server.url}/v1/sessions/{sid}"
    states = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        states.append(httpx.get(url, headers=ray_server.headers, timeout=30).json()["state"])
        if states[-1] == "active" and "restoring" in states:
            break
        time.sleep(0.1)
    assert "restoring" in states and states[-1] == "active", states
    rest = stream(ray_server, sid, msgs[12:])
    assert [m["seq"] for m in rest] == list(range(12, N)) and all(m["type"] == "pose" for m in rest)
    check_trajectory(ray_server, sid, answers + rest)
    info = httpx.get(url, headers=ray_server.headers).json()
    assert info["frames_received"] == N and info["next_seq"] == N
    assert len(re.findall(f"session {sid}: engine restored after its loss", full_log(ray_server))) == 2
    assert httpx.delete(url, headers=ray_server.headers).status_code == 204


def test_gpu_session_on_a_cpu_only_cluster_is_refused_at_create_fast(ray_server, frames):  # noqa: F811
    _, K = frames
    t0 = time.monotonic()
    r = httpx.post(ray_server.url + "/v1/sessions", headers=ray_server.headers, timeout=30,
                   json={"intrinsics": K, "config": {"mapping": {"renderer": "gsplat"}}})
    elapsed = time.monotonic() - t0
    assert r.status_code == 422, r.text
    err = r.json()["detail"]
    assert err["code"] == "invalid_config" and "1 GPU" in err["message"] and "GPU 0" in err["message"], err
    assert elapsed < 5.0, f"refused in {elapsed:.1f}s: it must not wait for a GPU that never comes"
    listed = httpx.get(ray_server.url + "/v1/sessions", headers=ray_server.headers).json()["sessions"]
    assert listed == [], "nothing left behind"
