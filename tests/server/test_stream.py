"""The WebSocket stream on the fake engine, in process: one answer per seq, errors keep the session alive, seq
rules, modes, flow control, persistence across an app restart."""

from __future__ import annotations

import time

import msgpack
import pytest
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from .conftest import AUTH, END, K320, OTHER_KEY, frame_msg, jpeg, unpack


def _session(c, **body):
    r = c.post("/v1/sessions", json={"intrinsics": K320, **body}, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def _answers_until_done(ws) -> tuple[list[dict], dict]:
    out = []
    while True:
        m = unpack(ws.receive_bytes())
        if m["type"] == "done":
            return out, m
        out.append(m)


def test_one_pose_per_frame_then_done(make_client):
    c = make_client()
    sid = _session(c)
    img = jpeg()
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        hello = unpack(ws.receive_bytes())
        assert hello["type"] == "hello" and hello["next_seq"] == 0 and hello["mode"] == "upload"
        for seq in range(6):
            ws.send_bytes(frame_msg(seq, img))
        ws.send_bytes(END)
        answers, done = _answers_until_done(ws)
    assert [a["seq"] for a in answers] == list(range(6))
    assert answers[0]["type"] == "pose" and answers[0]["status"] == "initializing" and answers[0]["T_wc"] is None
    assert all(a["type"] == "pose" and len(a["T_wc"]) == 16 for a in answers[1:])
    assert answers[3]["T_wc"][3] == pytest.approx(0.03)
    assert done["frames_received"] == 6 and done["next_seq"] == 6
    info = c.get(f"/v1/sessions/{sid}", headers=AUTH).json()
    assert info["frames_received"] == 6 and info["next_seq"] == 6
    traj = c.get(f"/v1/sessions/{sid}/trajectory", headers=AUTH).text.strip().splitlines()
    assert len(traj) == 5 and len(traj[0].split()) == 8


def test_token_in_query_and_auth_refusals(make_client):
    c = make_client()
    sid = _session(c)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream?token=test-key-1") as ws:
        assert unpack(ws.receive_bytes())["type"] == "hello"
    for url, headers, status, code in (
            (f"/v1/sessions/{sid}/stream", {}, 401, "unauthorized"),
            (f"/v1/sessions/{sid}/stream?token=wrong", {}, 401, "unauthorized"),
            (f"/v1/sessions/{sid}/stream", {"Authorization": f"Bearer {OTHER_KEY}"}, 404, "session_not_found"),
            ("/v1/sessions/not-a-session-id-at-all/stream", AUTH, 404, "session_not_found")):
        with pytest.raises(WebSocketDenialResponse) as denied, c.websocket_connect(url, headers=headers) as ws:
            ws.receive_bytes()
        assert denied.value.status_code == status and denied.value.json()["detail"]["code"] == code


def test_bad_messages_get_errors_and_the_session_goes_on(make_client):
    c = make_client(max_image_bytes=200_000, max_image_side=1000, max_message_bytes=1_000_000)
    sid = _session(c)
    img = jpeg()
    big = jpeg(600, 450, quality=100)
    assert 200_000 < len(big) < 1_000_000
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        sent = [
            (b"\xc1not msgpack", None, "bad_message"),
            (msgpack.packb([1, 2, 3]), None, "bad_message"),
            (msgpack.packb({"type": "frame", "timestamp": 0.0, "image": img}), None, "bad_message"),  # no seq
            (frame_msg(0, img), 0, "pose"),
            (msgpack.packb({"type": "frame", "seq": 1, "timestamp": "soon", "image": img}), 1, "bad_message"),
            (frame_msg(2, b"\xff\xd8\xff\xe0garbage"), 2, "corrupt_image"),
            (frame_msg(3, img, intrinsics=[0.0, 260.0, 160.0, 120.0]), 3, "invalid_intrinsics"),
            (frame_msg(4, img, intrinsics=[-5.0, 260.0, 160.0, 120.0]), 4, "invalid_intrinsics"),
            (frame_msg(5, img, intrinsics=[float("nan"), 260.0, 160.0, 120.0]), 5, "invalid_intrinsics"),
            (frame_msg(6, img), 6, "pose"),
            (frame_msg(6, img), 6, "non_monotonic_seq"),  # still in flight (or, once answered, its stored answer)
            (frame_msg(7, jpeg(160, 120)), 7, "resolution_changed"),
            (frame_msg(8, big), 8, "image_too_large"),
            (frame_msg(9, img, ts=float("inf")), 9, "bad_message"),
            (frame_msg(10, b"\0" * 1_200_000), 10, "message_too_large"),
            (frame_msg(11, img), 11, "pose"),
        ]
        for data, _, _ in sent:
            ws.send_bytes(data)
        ws.send_text("hello?")
        ws.send_bytes(END)
        answers, done = _answers_until_done(ws)
    want = [(seq, code) for _, seq, code in sent] + [(None, "bad_message")]
    got = [(a.get("seq"), a["type"] if a["type"] == "pose" else a["code"]) for a in answers]
    if (6, "non_monotonic_seq") not in got:  # the first seq-6 frame was answered before its copy was read
        want[want.index((6, "non_monotonic_seq"))] = (6, "pose")
    assert sorted(got, key=str) == sorted(want, key=str)
    first = {a["seq"]: a for a in answers if a.get("seq") is not None and a.get("code") != "non_monotonic_seq"}
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:  # reconnect, resend answered seqs
        assert unpack(ws.receive_bytes())["next_seq"] == 12
        ws.send_bytes(frame_msg(6, img))
        ws.send_bytes(frame_msg(8, img))
        assert unpack(ws.receive_bytes()) == first[6]
        assert unpack(ws.receive_bytes()) == first[8]
    assert done["frames_tracked"] >= 2 and done["next_seq"] == 12


def test_non_monotonic_seq_and_resolution_limit(make_client):
    c = make_client(max_image_side=200)
    sid = _session(c)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        ws.send_bytes(frame_msg(5, jpeg(160, 120)))
        ws.send_bytes(frame_msg(3, jpeg(160, 120)))  # below the highest, never answered
        ws.send_bytes(frame_msg(6, jpeg(320, 240)))  # 320 px > 200 px limit
        ws.send_bytes(END)
        answers, _ = _answers_until_done(ws)
    codes = {a["seq"]: a.get("code", a["type"]) for a in answers}
    assert codes == {5: "pose", 3: "non_monotonic_seq", 6: "resolution_too_large"}


def test_upload_window_bounds_frames_in_flight(make_client, fake_engine):
    fake_engine.track_seconds = 0.05
    c = make_client(upload_window=3, max_fps=1000)
    sid = _session(c)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        assert unpack(ws.receive_bytes())["window"] == 3
        for seq in range(10):
            ws.send_bytes(frame_msg(seq, jpeg()))
        ws.send_bytes(END)
        answers, done = _answers_until_done(ws)
    assert [a["type"] for a in answers] == ["pose"] * 10  # upload: nothing skipped
    assert [a["seq"] for a in answers] == list(range(10))


def test_live_mode_skips_stale_frames_and_says_why(make_client, fake_engine):
    fake_engine.track_seconds = 0.1
    c = make_client(max_fps=1000)
    sid = _session(c, mode="live")
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        assert unpack(ws.receive_bytes())["mode"] == "live"
        for seq in range(12):
            ws.send_bytes(frame_msg(seq, jpeg()))
            time.sleep(0.01)
        ws.send_bytes(END)
        answers, done = _answers_until_done(ws)
    assert sorted(a["seq"] for a in answers) == list(range(12))
    skipped = [a for a in answers if a["type"] == "skipped"]
    assert skipped and all(a["reason"] == "stale" for a in skipped)
    assert answers[-1]["type"] == "pose" and answers[-1]["seq"] == 11  # the newest frame is always tracked
    assert done["frames_skipped"] == len(skipped)


def test_live_mode_rate_limit(make_client):
    c = make_client(max_fps=5)
    sid = _session(c, mode="live")
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        for seq in range(10):
            ws.send_bytes(frame_msg(seq, jpeg()))
        ws.send_bytes(END)
        answers, _ = _answers_until_done(ws)
    assert sorted(a["seq"] for a in answers) == list(range(10))
    assert any(a["type"] == "skipped" and a["reason"] == "rate_limit" for a in answers)


def test_restart_restores_and_continues(make_client, fake_engine):
    c = make_client(checkpoint_every=4)
    sid = _session(c)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        for seq in range(10):
            ws.send_bytes(frame_msg(seq, jpeg()))
        ws.send_bytes(END)
        first, _ = _answers_until_done(ws)
    c.__exit__(None, None, None)  # server stops; a new app on the same data dir
    c2 = make_client(checkpoint_every=4)
    info = c2.get(f"/v1/sessions/{sid}", headers=AUTH).json()
    assert info["next_seq"] == 10
    while c2.get(f"/v1/sessions/{sid}", headers=AUTH).json()["state"] == "restoring":
        time.sleep(0.05)
    assert fake_engine.restored_frames == [10]  # the end-of-stream checkpoint covers all 10 frames
    with c2.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        assert unpack(ws.receive_bytes())["next_seq"] == 10
        ws.send_bytes(frame_msg(9, jpeg()))  # resend of the last: stored answer
        for seq in range(10, 14):
            ws.send_bytes(frame_msg(seq, jpeg()))
        ws.send_bytes(END)
        second, done = _answers_until_done(ws)
    assert second[0] == first[9]
    assert [a["seq"] for a in second[1:]] == [10, 11, 12, 13]
    assert second[1]["T_wc"][3] == pytest.approx(0.10)  # the engine resumed at frame index 10
    traj = c2.get(f"/v1/sessions/{sid}/trajectory", headers=AUTH).text.strip().splitlines()
    assert len(traj) == 13  # frames 1..13 (frame 0 initialising)


def test_delete_closes_the_stream(make_client):
    c = make_client()
    sid = _session(c)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        assert c.delete(f"/v1/sessions/{sid}", headers=AUTH).status_code == 204
        with pytest.raises(WebSocketDisconnect):
            ws.receive_bytes()


def test_finalized_session_refuses_frames(make_client):
    c = make_client()
    sid = _session(c)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        ws.send_bytes(frame_msg(0, jpeg()))
        assert unpack(ws.receive_bytes())["type"] == "pose"
    r = c.post(f"/v1/sessions/{sid}/finalize", headers=AUTH)
    assert r.status_code == 200 and r.json()["state"] == "ready"
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        ws.send_bytes(frame_msg(1, jpeg()))
        a = unpack(ws.receive_bytes())
    assert a["type"] == "error" and a["code"] == "session_finalized" and a["seq"] == 1
    c.__exit__(None, None, None)
    c2 = make_client()  # still ready after a restart (once its restore, on the session's worker, has run)
    deadline = time.monotonic() + 30
    while (state := c2.get(f"/v1/sessions/{sid}", headers=AUTH).json()["state"]) == "restoring":
        assert time.monotonic() < deadline, "restore did not finish"
        time.sleep(0.05)
    assert state == "ready"


def test_live_frame_dropped_at_disconnect_can_be_sent_again(make_client, fake_engine):
    fake_engine.track_seconds = 0.3
    c = make_client(max_fps=1000)
    sid = _session(c, mode="live")
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        for seq in range(3):  # 0 is tracked, 1 goes stale behind 2, 2 waits in the slot
            ws.send_bytes(frame_msg(seq, jpeg()))
        time.sleep(0.1)
    # disconnected while 2 was waiting: never answered, so never stored
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        assert unpack(ws.receive_bytes())["next_seq"] == 2
        ws.send_bytes(frame_msg(2, jpeg()))
        a = unpack(ws.receive_bytes())
    assert a["type"] == "pose" and a["seq"] == 2, a


def test_restore_replays_the_frames_after_the_checkpoint(make_client, fake_engine, tmp_path):
    c = make_client(checkpoint_every=4, upload_window=1)
    sid = _session(c)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        for seq in range(6):  # no `end`: the last checkpoint is the one at frame 4
            ws.send_bytes(frame_msg(seq, jpeg()))
            unpack(ws.receive_bytes())
    c.__exit__(None, None, None)
    c2 = make_client()
    while c2.get(f"/v1/sessions/{sid}", headers=AUTH).json()["state"] == "restoring":
        time.sleep(0.05)
    assert fake_engine.restored_frames == [4]
    traj = c2.get(f"/v1/sessions/{sid}/trajectory", headers=AUTH).text.strip().splitlines()
    assert len(traj) == 5  # frames 1..5: 1..3 from the checkpoint, 4 and 5 replayed from the log


def test_upload_reads_are_paced_to_max_fps(make_client):
    c = make_client(max_fps=20)
    sid = _session(c)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        t0 = time.monotonic()
        for seq in range(10):
            ws.send_bytes(frame_msg(seq, jpeg()))
        ws.send_bytes(END)
        answers, _ = _answers_until_done(ws)
        elapsed = time.monotonic() - t0
    assert [a["type"] for a in answers] == ["pose"] * 10  # paced, never skipped
    assert elapsed >= 8 / 20  # 10 frames at 20 fps, one frame of burst allowed


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_truncated_image_is_refused_and_the_session_goes_on(make_client, fmt):
    """A frame whose image was cut short gets corrupt_image (truncated), is not stored, and the next frame is
    tracked."""
    import cv2
    import numpy as np

    c = make_client()
    sid = _session(c)
    img = jpeg()
    if fmt == "png":
        ok, buf = cv2.imencode(".png", np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8))
        assert ok
        whole = buf.tobytes()
    else:
        whole = img
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        ws.send_bytes(frame_msg(0, img))
        assert unpack(ws.receive_bytes())["type"] == "pose"
        ws.send_bytes(frame_msg(1, whole[: len(whole) * 2 // 3]))
        a = unpack(ws.receive_bytes())
        assert a["type"] == "error" and a["seq"] == 1 and a["code"] == "corrupt_image", a
        assert "truncated" in a["message"], a
        ws.send_bytes(frame_msg(2, img))
        assert unpack(ws.receive_bytes())["type"] == "pose"
    sess = c.app.state.manager.lookup(c.app.state.manager.all()[0].owner, sid)
    assert [seq for _, seq, _ in sess.store.frames_from(0)] == [0, 2]  # the refused frame was not stored
