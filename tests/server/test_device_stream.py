"""Device poses on the wire: the server's per-frame checks (NaN, not rigid, device says not tracking, limited), the
message schema, and a stream where bad device poses are answered with the reason while every frame is tracked."""

from __future__ import annotations

import math

import numpy as np
import pytest
from omgs_client import protocol as P
from pydantic import ValidationError

from .conftest import AUTH, END, K320, frame_msg, jpeg, unpack

I16 = [1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]


def _msg(**fields) -> P.FrameMessage:
    return P.FrameMessage.model_validate({"type": "frame", "seq": 0, "timestamp": 0.0, "image": b"x", **fields})


def _pose(t=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0)) -> list[float]:
    from omgs_engine.lie import so3_exp

    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array(rotvec, float))
    T[:3, 3] = t
    return [float(v) for v in T.reshape(-1)]


def test_device_prior_checks_each_frame_and_names_the_problem():
    from omgs_server.stream import device_prior

    assert device_prior(_msg()) is None
    ok = device_prior(_msg(device_pose=_pose((0.1, 0.2, 0.3), (0.1, 0.2, 0.3)), gravity=[0, -9.81, 0]))
    assert ok.weight == 1.0 and ok.reason is None and np.allclose(ok.gravity, [0, -1, 0])
    assert np.allclose(ok.T_wc.reshape(-1), _pose((0.1, 0.2, 0.3), (0.1, 0.2, 0.3)))
    # float32 rounding is brought back to a rotation, not refused
    rounded = np.array(_pose(rotvec=(0.3, 0.1, 0.0)), np.float32).astype(float) * (1 + 1e-6)
    rounded[15] = 1.0
    r = device_prior(_msg(device_pose=[float(v) for v in rounded]))
    assert r.weight == 1.0 and np.allclose(r.T_wc[:3, :3] @ r.T_wc[:3, :3].T, np.eye(3), atol=1e-12)

    def rejected(**fields) -> str:
        d = device_prior(_msg(**fields))
        assert d.weight == 0.0
        return d.reason

    assert "NaN" in rejected(device_pose=[math.nan] + I16[1:])
    assert "NaN" in rejected(device_pose=I16[:3] + [math.inf] + I16[4:])
    scaled = list(I16)
    scaled[0] = scaled[5] = scaled[10] = 2.0
    assert "not rigid" in rejected(device_pose=scaled)
    mirrored = list(I16)
    mirrored[0] = -1.0
    assert "not rigid" in rejected(device_pose=mirrored)
    assert "last row" in rejected(device_pose=I16[:12] + [0.0, 0.0, 1.0, 1.0])
    assert "out of range" in rejected(device_pose=_pose((1e5, 0, 0)))
    assert "no tracking" in rejected(device_pose=I16, device_tracking_state="not_available")
    assert "[0, 1]" in rejected(device_pose=I16, device_confidence=1.5)
    limited = device_prior(_msg(device_pose=I16, device_tracking_state="limited", device_confidence=0.5))
    assert 0 < limited.weight < 0.3 and "limited" in limited.reason and "0.50" in limited.reason
    g = device_prior(_msg(device_pose=I16, gravity=[0.0, 0.0, 0.0]))
    assert g.weight == 1.0 and g.gravity is None and "gravity ignored" in g.reason


def test_malformed_device_fields_are_a_bad_message():
    with pytest.raises(ValidationError, match="16 floats"):
        _msg(device_pose=[1.0, 2.0])
    with pytest.raises(ValidationError, match="numbers only"):
        _msg(device_pose=["a"] * 16)
    with pytest.raises(ValidationError, match="3 floats"):
        _msg(device_pose=I16, gravity=[0.0, 1.0])
    with pytest.raises(ValidationError):
        _msg(device_pose=I16, device_tracking_state="great")
    m = _msg(device_pose=[int(v) for v in I16], device_confidence=1)  # integers are numbers too
    assert m.device_pose == I16 and m.device_confidence == 1.0


@pytest.fixture
def device_engine(fake_engine, monkeypatch):
    """The fake engine behind the session's real pose answerer (device verdicts and pose sources as SlamSystem)."""
    from omgs_engine import system
    from omgs_engine.config import DevicePriorConfig
    from omgs_engine.system.device import PoseAnswerer

    class DeviceFake(fake_engine):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.answers = PoseAnswerer(DevicePriorConfig())
            self.devices = []

        def push(self, frame):
            f, verdict = self.answers.screen(frame)
            self.devices.append(frame.device)
            return self.answers.answer(f, super().push(f), verdict)

        def status(self):
            return {**super().status(), "device": self.answers.status()}

    monkeypatch.setattr(system, "SlamSystem", DeviceFake)
    return DeviceFake


def test_stream_answers_bad_device_poses_with_the_reason_and_tracks_every_frame(make_client, device_engine):
    c = make_client()
    r = c.post("/v1/sessions", json={"intrinsics": K320}, headers=AUTH)
    sid = r.json()["session_id"]
    img = jpeg()
    scaled = list(I16)
    scaled[0] = 3.0
    poses = {0: _pose((0, 0, 0.0)), 1: _pose((0, 0, 0.01)), 2: [math.nan] * 16, 3: scaled, 4: _pose((0, 0, 5.0)),
             5: _pose((0, 0, 0.03))}
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=dict(AUTH)) as ws:
        assert unpack(ws.receive_bytes())["type"] == "hello"
        for seq in range(6):
            ws.send_bytes(frame_msg(seq, img, device_pose=poses[seq]))
        ws.send_bytes(frame_msg(6, img, device_pose=[1.0, 2.0]))  # malformed: the frame is refused, clearly
        ws.send_bytes(frame_msg(7, img))  # no device pose: fine too
        ws.send_bytes(END)
        answers = []
        while True:
            m = unpack(ws.receive_bytes())
            if m["type"] == "done":
                break
            answers.append(m)
    by_seq = {a["seq"]: a for a in answers}
    assert [by_seq[s]["type"] for s in range(8)] == ["pose"] * 6 + ["error", "pose"]
    assert by_seq[0]["device_pose"] == "used" and by_seq[0]["pose_source"] == "device"
    assert by_seq[0]["T_wc"] is not None and by_seq[0]["status"] == "initializing"  # a pose from the first frame
    assert by_seq[2]["device_pose"] == "rejected" and "NaN" in by_seq[2]["device_pose_reason"]
    assert by_seq[3]["device_pose"] == "rejected" and "not rigid" in by_seq[3]["device_pose_reason"]
    assert by_seq[4]["device_pose"] == "rejected" and "m/s" in by_seq[4]["device_pose_reason"]
    assert by_seq[5]["device_pose"] == "used"
    assert by_seq[6]["code"] == "bad_message" and "16 floats" in by_seq[6]["message"]
    assert by_seq[7]["device_pose"] is None and by_seq[7]["T_wc"] is not None
    info = c.get(f"/v1/sessions/{sid}", headers=AUTH).json()
    assert info["device"]["world"] == "device" and info["device"]["device_rejected"] == 3
    # a client that knows nothing of the new fields still reads the answers
    assert P.PoseAnswer.model_validate(by_seq[3]).T_wc is not None
