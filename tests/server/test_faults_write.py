"""Write errors injected into the store (a full disk, a read-only one), in process on the fake engine: the frame gets a
``storage_error`` answer and is not acknowledged, the server stays up, /healthz and /metrics say degraded, and the
same seqs go through once writes work again; a restart then restores exactly the acknowledged frames. Also the
sessions' folders damaged between runs: the server opens, each session says what was found."""

from __future__ import annotations

import errno
import shutil
import time

import pytest

from omgs_server import faults

from .conftest import AUTH, END, K320, frame_msg, jpeg, unpack


@pytest.fixture(autouse=True)
def _healed():
    yield
    faults.heal()


def _session(c, **body):
    r = c.post("/v1/sessions", json={"intrinsics": K320, **body}, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def _send(ws, seqs, img) -> list[dict]:
    """Send the seqs (upload mode), read one answer per seq."""
    for s in seqs:
        ws.send_bytes(frame_msg(s, img))
    return [unpack(ws.receive_bytes()) for _ in seqs]


def _health(c) -> dict:
    r = c.get("/healthz")
    assert r.status_code == 200
    return r.json()


def _metric(c, name: str) -> float:
    text = c.get("/metrics", headers=AUTH).text
    line = next(ln for ln in text.splitlines() if ln.startswith(name + " ") or ln.startswith(name + "{"))
    return float(line.split()[-1])


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_write_errors_answer_storage_error_and_recover(make_client, fake_engine, code):
    c = make_client()
    sid = _session(c)
    img = jpeg()
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        ok = _send(ws, range(5), img)
        assert [a["type"] for a in ok] == ["pose"] * 5
        faults.fail_writes(code)
        bad = _send(ws, range(5, 9), img)
        assert [(a["type"], a["code"], a["seq"]) for a in bad] == [("error", "storage_error", s) for s in range(5, 9)]
        health = _health(c)
        assert health["status"] == "degraded" and health["storage_degraded"] == 1 and health["storage_errors"] >= 4
        assert _metric(c, "omgs_storage_degraded") == 1 and _metric(c, "omgs_storage_errors_total") >= 4
        info = c.get(f"/v1/sessions/{sid}", headers=AUTH).json()
        assert info["next_seq"] == 5 and info["storage_error"] and info["frames_received"] == 5
        r = c.post(f"/v1/sessions/{sid}/finalize", headers=AUTH)
        assert r.status_code == 503 and r.json()["detail"]["code"] == "storage_error"
        r = c.post("/v1/sessions", json={"intrinsics": K320}, headers=AUTH)
        assert r.status_code == 503 and r.json()["detail"]["code"] == "storage_error"

        faults.heal()
        again = _send(ws, range(5, 11), img)  # the refused seqs, then new ones
        assert [(a["type"], a["seq"]) for a in again] == [("pose", s) for s in range(5, 11)]
        assert again[0]["T_wc"][3] == pytest.approx(0.05)  # frame index 5: the refused frames left no trace
        ws.send_bytes(END)
        while unpack(ws.receive_bytes())["type"] != "done":
            pass
    assert _health(c)["status"] == "ok" and _metric(c, "omgs_storage_degraded") == 0
    # the engine holds each frame once, in order (it was rebuilt from the store after the refused frames)
    sess = c.app.state.manager.lookup(c.app.state.manager.all()[0].owner, sid)
    assert [i for i, _ in sess.system.frames] == list(range(11))

    c2 = make_client()  # restart: exactly the acknowledged frames come back
    info = c2.get(f"/v1/sessions/{sid}", headers=AUTH).json()
    assert info["next_seq"] == 11 and info["frames_received"] == 11 and info["storage_error"] is None


def test_write_errors_in_live_mode(make_client, fake_engine):
    c = make_client()
    sid = _session(c, mode="live")
    img = jpeg()
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        ws.send_bytes(frame_msg(0, img))
        assert unpack(ws.receive_bytes())["type"] == "pose"
        faults.fail_writes(errno.ENOSPC)
        ws.send_bytes(frame_msg(1, img))
        a = unpack(ws.receive_bytes())
        assert a["code"] == "storage_error" and a["seq"] == 1
        faults.heal()
        ws.send_bytes(frame_msg(1, img))
        a = unpack(ws.receive_bytes())
        assert a["type"] == "pose" and a["seq"] == 1
    assert _health(c)["status"] == "ok"


def test_server_opens_damaged_session_folders_and_says_what_was_found(make_client, fake_engine):
    c = make_client(checkpoint_every=3)
    img = jpeg()
    sids = [_session(c) for _ in range(4)]
    for sid in sids:
        with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
            unpack(ws.receive_bytes())
            assert [a["type"] for a in _send(ws, range(7), img)] == ["pose"] * 7
            ws.send_bytes(END)
            while unpack(ws.receive_bytes())["type"] != "done":
                pass
    mgr = c.app.state.manager
    root = mgr.data_dir / "sessions"
    c.__exit__(None, None, None)

    torn, flipped, no_index, no_ckpt_file = (root / s for s in sids)
    with open(torn / "stream.log", "ab") as f:  # a torn record at the end
        f.write(b"OMG2" + b"\x07" * 9)
    data = bytearray((flipped / "stream.log").read_bytes())
    data[len(data) // 2] ^= 0x10  # one bit, in the middle of the log
    (flipped / "stream.log").write_bytes(bytes(data))
    for p in no_index.glob("meta.sqlite*"):
        p.unlink()
    ck = next((no_ckpt_file / "checkpoints").glob("ckpt-*"))
    (ck / "fake.json").unlink()
    junk = root / ("J" * 24)  # a folder that is no session at all: garbage everywhere
    junk.mkdir()
    (junk / "stream.log").write_bytes(b"\x00garbage" * 50)
    (junk / "meta.sqlite").write_bytes(b"junk" * 100)
    shutil.copy(junk / "stream.log", root / "not-a-session-id")

    fake_engine.restored_frames = []
    c2 = make_client(checkpoint_every=3)
    assert _health(c2)["status"] == "ok"
    infos = {}
    for sid in sids:
        for _ in range(200):
            infos[sid] = c2.get(f"/v1/sessions/{sid}", headers=AUTH).json()
            if infos[sid]["state"] != "restoring":
                break
    t, f, n, k = (infos[s] for s in sids)
    assert t["next_seq"] == 7 and "torn" in t["recovery"]["problems"][0] and "answers_lost" not in t["recovery"]
    assert f["recovery"]["answers_lost"] >= 1 and f["next_seq"] == f["recovery"]["seqs_lost"][0]
    assert "checksum" in f["recovery"]["problems"][0] or "torn" in f["recovery"]["problems"][0]
    assert n["next_seq"] == 7 and "index missing" in n["recovery"]["problems"][0]
    assert k["next_seq"] == 7 and "fake.json is missing" in k["recovery"]["checkpoints_skipped"][0]
    assert all(i["state"] == "ready" or i["state"] == "active" for i in infos.values())
    # every acknowledged answer of the intact sessions is resent as stored
    with c2.websocket_connect(f"/v1/sessions/{sids[2]}/stream", headers=dict(AUTH)) as ws:
        assert unpack(ws.receive_bytes())["next_seq"] == 7
        ws.send_bytes(frame_msg(3, img))
        a = unpack(ws.receive_bytes())
        assert a["type"] == "pose" and a["seq"] == 3 and a["T_wc"][3] == pytest.approx(0.03)
    # the flipped session continues from its last good seq
    with c2.websocket_connect(f"/v1/sessions/{sids[1]}/stream", headers=dict(AUTH)) as ws:
        nxt = unpack(ws.receive_bytes())["next_seq"]
        a = _send(ws, range(nxt, 7), img)
        assert [x["type"] for x in a] == ["pose"] * (7 - nxt)


def test_write_error_on_the_first_frame(make_client, fake_engine):
    """The first frame also stores the session's frame size and intrinsics: refused there, nothing of it stays."""
    c = make_client()
    r = c.post("/v1/sessions", json={}, headers=AUTH)  # no intrinsics: the first frame's own are stored
    sid = r.json()["session_id"]
    img = jpeg()
    k = [260.0, 260.0, 159.5, 119.5]
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        faults.fail_writes(errno.ENOSPC)
        ws.send_bytes(frame_msg(0, img, intrinsics=k))
        assert unpack(ws.receive_bytes())["code"] == "storage_error"
        assert c.get(f"/v1/sessions/{sid}", headers=AUTH).json()["intrinsics"] is None
        faults.heal()
        ws.send_bytes(frame_msg(0, img, intrinsics=k))
        assert unpack(ws.receive_bytes())["type"] == "pose"
    info = make_client().get(f"/v1/sessions/{sid}", headers=AUTH).json()
    assert info["intrinsics"]["fx"] == 260.0 and info["next_seq"] == 1


def test_finalized_session_without_a_final_checkpoint_is_refined_again(make_client, fake_engine):
    """A crash between storing 'ready' and writing the final checkpoint: the restore runs the refinement again and
    writes that checkpoint, so a 'ready' session always holds the refined map."""
    import json

    c = make_client()
    sid = _session(c)
    img = jpeg()
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        unpack(ws.receive_bytes())
        _send(ws, range(4), img)
    assert c.post(f"/v1/sessions/{sid}/finalize", headers=AUTH).json()["state"] == "ready"
    root = c.app.state.manager.data_dir / "sessions" / sid / "checkpoints"
    c.__exit__(None, None, None)
    (ck,) = root.glob("ckpt-*")
    info = json.loads((ck / "server.json").read_text())
    assert info["final"] is True
    (ck / "server.json").write_text(json.dumps({**info, "final": False}))  # as if the final one was never written
    c2 = make_client()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # restoring, then finalizing (the refinement run again), then ready
        state = c2.get(f"/v1/sessions/{sid}", headers=AUTH).json()["state"]
        if state not in ("restoring", "finalizing"):
            break
        time.sleep(0.05)
    assert state == "ready"
    (ck,) = root.glob("ckpt-*")
    assert json.loads((ck / "server.json").read_text())["final"] is True
