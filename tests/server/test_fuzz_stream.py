"""The WebSocket stream fuzzed with Hypothesis in process (fake engine): hostile msgpack, images that lie, seq games,
absurd intrinsics; every case answered (or closed with a code), the session usable after it, nothing stored for a
rejected frame, RSS bounded. scripts/fuzz_stream.py runs more cases and records them."""

from __future__ import annotations

import msgpack
import pytest

from .conftest import AUTH, KEY, frame_msg, load_script, unpack

CASES = 1500  # ~20-40 s on 2 shared cores


@pytest.fixture(scope="module")
def fz():
    return load_script("fuzz_stream")


@pytest.fixture(scope="module")
def images(fz):
    return fz.lying_images()


def test_stream_fuzz(make_client, fz, images, capsys):
    c = make_client(max_fps=100000, max_sessions=256, **fz.LIMITS)
    res = fz.run_cases(c, AUTH, c.app.state.manager, cases=CASES, seed=0, images=images)
    with capsys.disabled():
        print(f"\nstream fuzz: {res['cases']} cases, {res['frames_acknowledged']} good frames acknowledged, "
              f"{res['frames_stored']} stored, RSS {res['rss_mb_start']} -> max {res['rss_mb_max']} MiB")
    assert res["cases"] >= CASES * 0.9
    assert res["frames_stored"] == res["frames_acknowledged"]


def _session(c, fz):
    K = fz.K
    r = c.post("/v1/sessions", headers=AUTH, json={"intrinsics": {"fx": K[0], "fy": K[1], "cx": K[2], "cy": K[3],
                                                                  "width": fz.W, "height": fz.H}})
    assert r.status_code == 201
    return r.json()["session_id"]


@pytest.mark.parametrize("name, code", [
    ("png_header_30000", "resolution_too_large"),  # was internal_error: Pillow's DecompressionBombError
    ("jpeg_header_30000", "resolution_too_large"),
    ("png_bomb_20000", "resolution_too_large"),
    ("png_header_zero", "corrupt_image"),
    ("empty", "corrupt_image"),
    ("png_magic_garbage", "corrupt_image"),
    ("jpeg_magic_garbage", "corrupt_image"),
    ("jpeg_header_1024x768", "corrupt_image"),  # was decoded (the missing blocks grey) and tracked
    ("jpeg_truncated", "corrupt_image"),
    ("jpeg_no_eoi", "corrupt_image"),
    ("gif", "corrupt_image"),
    ("one_pixel_png", "intrinsics_mismatch"),
])
def test_lying_images_get_their_code(make_client, fz, images, name, code):
    c = make_client(**fz.LIMITS)
    sid = _session(c, fz)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=AUTH) as ws:
        unpack(ws.receive_bytes())
        ws.send_bytes(frame_msg(0, images[name]))
        a = unpack(ws.receive_bytes())
        assert a["type"] == "error" and a["seq"] == 0 and a["code"] == code, a
        ws.send_bytes(frame_msg(1, fz.jpeg_bytes()))
        assert unpack(ws.receive_bytes())["type"] == "pose"
    sess = c.app.state.manager.lookup(c.app.state.manager.all()[0].owner, sid)
    assert [seq for _, seq, _ in sess.store.frames_from(0)] == [1]  # the rejected frame was not stored


@pytest.mark.parametrize("k", [[-60.0, 60.0, 31.5, 23.5], [0.0, 60.0, 31.5, 23.5], [float("nan"), 60.0, 31.5, 23.5],
                               [60.0, float("inf"), 31.5, 23.5], [60.0, 60.0, -500.0, 23.5],
                               [60.0, 60.0, 31.5, 1e9], [60.0, 60.0, 64.0, 10.0]])
def test_absurd_intrinsics_are_refused(make_client, fz, k):
    c = make_client(**fz.LIMITS)
    sid = _session(c, fz)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=AUTH) as ws:
        unpack(ws.receive_bytes())
        ws.send_bytes(frame_msg(0, fz.jpeg_bytes(), intrinsics=k))
        a = unpack(ws.receive_bytes())
    assert a["type"] == "error" and a["code"] == "invalid_intrinsics", a


def test_deep_nesting_and_garbage_keep_the_stream(make_client, fz):
    c = make_client(**fz.LIMITS)
    sid = _session(c, fz)
    with c.websocket_connect(f"/v1/sessions/{sid}/stream", headers=AUTH) as ws:
        unpack(ws.receive_bytes())
        for data in (b"\x91" * 100000 + b"\xc0", b"\xdd\xff\xff\xff\xff", b"\xc1", msgpack.packb({"type": None})):
            ws.send_bytes(data)
            a = unpack(ws.receive_bytes())
            assert a["type"] == "error" and a["seq"] is None and a["code"] == "bad_message", a
        ws.send_bytes(frame_msg(0, fz.jpeg_bytes()))
        assert unpack(ws.receive_bytes())["type"] == "pose"
    assert KEY
