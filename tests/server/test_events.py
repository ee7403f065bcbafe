"""``GET /v1/sessions/{id}/events``: coalescing per subscriber (a slow reader never slows the publisher), auth and
scoping, and the SDK's sync and async iterators against a real uvicorn server (fake engine, in-process)."""

from __future__ import annotations

import asyncio
import threading
import time

import httpx
import msgpack
import pytest
from script_support import free_port
from websockets.sync.client import connect

from .conftest import AUTH, END, K320, KEY, OTHER_KEY, frame_msg, jpeg


def _answer(seq: int, keyframe: bool = False):
    from omgs_server.session import Answer

    T = [1.0, 0, 0, 0.01 * seq, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    data = msgpack.packb({"type": "pose", "seq": seq, "timestamp": seq / 30, "T_wc": T, "status": "tracking",
                          "keyframe": keyframe})
    return Answer(seq, "pose", data, time.monotonic())


class _Sess:
    id = "s1"
    deleted = False


def test_subscriber_keeps_the_newest_pose_and_status_and_bounds_keyframes():
    from omgs_server.events import MAX_KEYFRAME_EVENTS, Subscriber

    async def run():
        sub = Subscriber()
        for i in range(500):
            sub.offer("pose", f'{{"seq": {i}}}')
            sub.offer("status", f'{{"n": {i}}}')
        for i in range(MAX_KEYFRAME_EVENTS + 10):
            sub.offer("keyframe", f'{{"seq": {i}}}')
        assert sub.wake.is_set()
        out = sub.take()
        kinds = [k for k, _ in out]
        assert kinds == ["keyframe"] * MAX_KEYFRAME_EVENTS + ["pose", "status"]
        assert out[0][1] == '{"seq": 10}' and out[-2][1] == '{"seq": 499}' and out[-1][1] == '{"n": 499}'
        assert sub.dropped == 10 and not sub.wake.is_set() and sub.take() == []

    asyncio.run(run())


def test_a_reader_that_never_reads_does_not_slow_the_publisher():
    """The worker thread's call returns in microseconds whether or not a subscriber reads; what waits for a stuck
    reader is one pose, one status and at most MAX_KEYFRAME_EVENTS keyframes."""
    from omgs_server.events import MAX_KEYFRAME_EVENTS, EventHub

    async def run():
        hub = EventHub()
        hub.bind(asyncio.get_running_loop())
        sub = hub.subscribe(_Sess())
        hub._feeds["s1"].ticker.cancel()  # no engine behind _Sess: no status ticker

        def publish():
            times = []
            for seq in range(3000):
                t0 = time.perf_counter()
                hub.answer("s1", _answer(seq, keyframe=seq % 10 == 0))
                times.append(time.perf_counter() - t0)
            return times

        times = await asyncio.to_thread(publish)
        await asyncio.sleep(0.05)  # let the loop deliver
        times = sorted(times[10:])  # the first calls import and build the event models
        assert times[len(times) // 2] < 1e-3 and sum(times) < 1.5, (times[len(times) // 2], times[-1])
        assert len(sub.keyframes) == MAX_KEYFRAME_EVENTS and sub.dropped == 300 - MAX_KEYFRAME_EVENTS
        assert '"seq":2999' in sub.latest["pose"]
        hub.unsubscribe("s1", sub)
        assert not hub._feeds["s1"].subs
        t0 = time.perf_counter()
        hub.answer("s1", _answer(3000))  # nobody listens: nothing is built
        assert time.perf_counter() - t0 < 1e-3

    asyncio.run(run())


def test_events_need_the_owner_key(make_client):
    c = make_client()
    sid = c.post("/v1/sessions", json={"intrinsics": K320}, headers=AUTH).json()["session_id"]
    r = c.get(f"/v1/sessions/{sid}/events")
    assert r.status_code == 401 and r.json()["detail"]["code"] == "unauthorized"
    r = c.get(f"/v1/sessions/{sid}/events", headers={"Authorization": f"Bearer {OTHER_KEY}"})
    assert r.status_code == 404 and r.json()["detail"]["code"] == "session_not_found"
    r = c.get(f"/v1/sessions/{sid}/frames/latest", headers=AUTH)
    assert r.status_code == 409 and r.json()["detail"]["code"] == "session_not_ready"


@pytest.fixture
def live_url(tmp_path, fake_engine):
    """A real uvicorn server (its own thread) on the fake engine: SSE needs a real HTTP server to stream."""
    import uvicorn
    from omgs_server.app import create_app
    from omgs_server.settings import ServerSettings

    settings = ServerSettings(data_dir=tmp_path / "data", api_keys=f"{KEY},{OTHER_KEY}", fsync=False)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline and t.is_alive(), "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    t.join(10)


def _push(url: str, sid: str, n: int) -> None:
    with connect(f"{url.replace('http', 'ws')}/v1/sessions/{sid}/stream",
                 additional_headers=AUTH, max_size=None) as ws:
        ws.recv(timeout=10)  # hello
        for seq in range(n):
            ws.send(frame_msg(seq, jpeg(seed=seq)))
            ws.recv(timeout=10)
        ws.send(END)
        ws.recv(timeout=10)  # done


def test_sdk_iterators_follow_a_stream(live_url):
    from omgs_client import AsyncOmgsClient, OmgsClient
    from omgs_client.events import PoseEvent, StatusEvent

    with OmgsClient(live_url, api_key=KEY) as c:
        sid = c.create_session(intrinsics=K320).session_id
        got: list = []

        def listen():
            for ev in c.events(sid):
                got.append(ev)
                if isinstance(ev, StatusEvent) and ev.frames_received >= 12:
                    return

        t = threading.Thread(target=listen)
        t.start()
        time.sleep(0.3)  # subscribed before the frames come
        _push(live_url, sid, 12)
        t.join(20)
        assert not t.is_alive()
        poses = [e for e in got if isinstance(e, PoseEvent)]
        assert poses and poses[-1].seq == 11 and poses[-1].T_wc[3] == pytest.approx(0.11)
        assert [p.seq for p in poses] == sorted({p.seq for p in poses}), "in order, none twice"
        st = [e for e in got if isinstance(e, StatusEvent)][-1]
        assert st.frames_tracked == 11 and st.state == "active" and st.last_seq == 11

        r = httpx.get(f"{live_url}/v1/sessions/{sid}/frames/latest", headers=AUTH)
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert r.content == jpeg(seed=11) and r.headers["x-omgs-seq"] == "11"
        assert [float(v) for v in r.headers["x-omgs-t-wc"].split(",")][3] == pytest.approx(0.11)

    async def first_status():
        async with AsyncOmgsClient(live_url, api_key=KEY) as ac:
            async for ev in ac.events(sid):
                if isinstance(ev, StatusEvent):
                    return ev

    st = asyncio.run(asyncio.wait_for(first_status(), 10))
    assert st.frames_received == 12 and st.fps >= 0

    # deleting the session ends its streams
    with OmgsClient(live_url, api_key=KEY) as c:
        ended = threading.Event()

        def drain():
            for _ in c.events(sid):
                pass
            ended.set()

        threading.Thread(target=drain, daemon=True).start()
        time.sleep(0.3)
        c.delete_session(sid)
        assert ended.wait(10), "the event stream did not end with its session"


def test_the_events_endpoint_is_in_the_openapi_document():
    import json

    from omgs_server.openapi import document

    doc = json.loads(document())
    op = doc["paths"]["/v1/sessions/{session_id}/events"]["get"]
    schemas = op["responses"]["200"]["content"]["text/event-stream"]["schema"]["oneOf"]
    assert {s["title"] for s in schemas} == {"PoseEvent", "KeyframeEvent", "StatusEvent"}
    assert {"/v1/sessions/{session_id}/keyframes", "/v1/sessions/{session_id}/frames/latest"} <= set(doc["paths"])


def test_iterators_say_when_the_server_cannot_be_reached():
    from omgs_client import AsyncOmgsClient, OmgsClient
    from omgs_client.errors import ConnectionFailed

    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    with OmgsClient(url, api_key=KEY) as c, pytest.raises(ConnectionFailed, match="cannot reach"):
        next(iter(c.events("abc")))

    async def first():
        async with AsyncOmgsClient(url, api_key=KEY) as ac:
            async for ev in ac.events("abc"):
                return ev

    with pytest.raises(ConnectionFailed, match="cannot reach"):
        asyncio.run(first())
