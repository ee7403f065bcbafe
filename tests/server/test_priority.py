"""Live frames first (omgs_server.priority.LiveFirst): an upload frame waits while a live frame is tracked, at most
``max_wait_s``; while live sessions stream, upload frames go one at a time."""

from __future__ import annotations

import threading
import time

from omgs_server.priority import LiveFirst


def _upload_started_after(gate: LiveFirst, started: list, release: threading.Event | None = None) -> threading.Thread:
    def run():
        with gate.upload_frame():
            started.append(time.monotonic())
            if release is not None:
                release.wait(5)

    t = threading.Thread(target=run)
    t.start()
    return t


def test_an_upload_frame_waits_for_the_live_frame_being_tracked():
    gate = LiveFirst(max_wait_s=5.0)
    started: list = []
    with gate.live_frame():
        t = _upload_started_after(gate, started)
        time.sleep(0.3)
        assert started == []  # held while the live frame is in the engine
        t_live_done = time.monotonic()
    t.join(5)
    assert len(started) == 1 and started[0] >= t_live_done
    assert gate.upload_waits == 1 and gate.upload_wait_s >= 0.25


def test_the_wait_is_bounded_so_uploads_always_progress():
    gate = LiveFirst(max_wait_s=0.2)
    started: list = []
    with gate.live_frame():
        t0 = time.monotonic()
        t = _upload_started_after(gate, started)
        t.join(5)
        assert len(started) == 1 and 0.15 <= started[0] - t0 < 2.0  # went on after max_wait_s, live frame or not


def test_while_live_sessions_stream_uploads_go_one_at_a_time_and_not_at_all_when_off():
    gate = LiveFirst(max_wait_s=5.0)
    with gate.live_frame():
        pass  # a live session streams: for the next second it counts as streaming
    started: list = []
    release = threading.Event()
    first = _upload_started_after(gate, started, release)
    time.sleep(0.1)
    second = _upload_started_after(gate, started, release)
    time.sleep(0.3)
    assert len(started) == 1  # the second upload frame waits for the first
    release.set()
    first.join(5)
    second.join(5)
    assert len(started) == 2
    off = LiveFirst(max_wait_s=0.0)
    started.clear()
    with off.live_frame():
        t = _upload_started_after(off, started)
        t.join(5)
        assert len(started) == 1 and off.upload_waits == 0


def test_the_waits_are_in_the_metrics(make_client):
    """An upload frame that came while a live frame was in the engine waited for it, and /metrics says so."""
    from .conftest import AUTH, K320, frame_msg, jpeg, unpack

    c = make_client(live_first_wait_s=0.3)
    gate = c.app.state.manager.live_first
    sid = c.post("/v1/sessions", json={"intrinsics": K320, "mode": "upload"}, headers=AUTH).json()["session_id"]
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        with gate.live_frame():  # a live session's frame is being tracked
            ws.send_bytes(frame_msg(0, jpeg()))
            answer = unpack(ws.receive_bytes())
    assert answer["type"] == "pose"
    text = c.get("/metrics", headers=AUTH).text
    values = {ln.split()[0]: float(ln.split()[1]) for ln in text.splitlines() if ln.startswith("omgs_upload_wait")}
    assert values["omgs_upload_waits_total"] == 1
    assert values["omgs_upload_wait_seconds_total"] >= 0.25
