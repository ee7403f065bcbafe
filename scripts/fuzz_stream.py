"""Fuzz the WebSocket frame stream with Hypothesis, in process (the ASGI app on the fake engine, Starlette's
TestClient): hostile msgpack, images that lie, seq games, absurd intrinsics.

    python scripts/fuzz_stream.py --cases 2000        # writes benchmarks/results/fuzz_stream.json

Each case sends one hostile message, then one good frame with the next seq, and checks:

- the hostile message gets exactly one answer (``pose``/``skipped``/``error`` with a listed code; for a message with
  no usable seq an error with ``seq = None``), or a clean close with a code; never a server exception;
- the good frame after it gets its pose: the session stays usable;
- at the end, the session's log holds exactly the frames answered with a pose (nothing stored for a rejected frame),
  every stored answer equals the one sent, and the process RSS stayed bounded.

``run_cases()`` is the library the test (tests/server/test_fuzz_stream.py, small budget) and this script share.
"""

from __future__ import annotations

import argparse
import io
import json
import platform
import struct
import subprocess
import sys
import time
import zlib
from datetime import datetime, timezone
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SEQ_MAX = 2**62
W, H = 64, 48
K = [60.0, 60.0, 31.5, 23.5]
LIMITS = {"max_image_bytes": 400_000, "max_image_side": 1024, "max_image_pixels": 1024 * 768,
          "max_message_bytes": 600_000}


# ---------------------------------------------------------------------------------------------------- images


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_claiming(width: int, height: int, idat: bytes = b"", color_type: int = 0) -> bytes:
    """A PNG whose header says ``width x height`` (8-bit), with ``idat`` as its only data."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, color_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat)
            + _png_chunk(b"IEND", b""))


def png_bomb(width: int, height: int) -> bytes:
    """A real grayscale PNG of ``width x height`` zeros: tiny on the wire, ``width * height`` bytes decoded."""
    row = b"\0" * (width + 1)  # filter byte + pixels
    z = zlib.compressobj(9)
    parts = [z.compress(row) for _ in range(height)]
    parts.append(z.flush())
    return png_claiming(width, height, b"".join(parts))


def jpeg_bytes(width: int = W, height: int = H, seed: int = 0) -> bytes:
    import cv2

    img = np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()


def jpeg_claiming(width: int, height: int) -> bytes:
    """A small real JPEG whose SOF header is rewritten to say ``width x height``."""
    data = bytearray(jpeg_bytes(16, 16))
    i = 2
    while i < len(data):
        marker = data[i + 1]
        seg = struct.unpack(">H", data[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            data[i + 5:i + 9] = struct.pack(">HH", height, width)
            return bytes(data)
        i += 2 + seg
    raise AssertionError("no SOF marker")


def other_format(fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (W, H), (10, 20, 30)).save(buf, format=fmt)
    return buf.getvalue()


def lying_images() -> dict[str, bytes]:
    """Named images that lie about what they are (built once; the bombs take a moment)."""
    import cv2

    good = jpeg_bytes()
    one = cv2.imencode(".png", np.zeros((1, 1, 3), np.uint8))[1].tobytes()
    return {
        "empty": b"",
        "one_pixel_png": one,
        "png_header_30000": png_claiming(30000, 30000),
        "png_header_65535x1": png_claiming(65535, 1),
        "png_header_zero": png_claiming(0, 0),
        "jpeg_header_30000": jpeg_claiming(30000, 30000),
        "jpeg_header_1024x768": jpeg_claiming(1024, 768),  # within the limits, but the data is 16x16
        "png_bomb_1024x768": png_bomb(1024, 768),  # at the pixel limit: decodes (a resolution change)
        "png_bomb_20000": png_bomb(20000, 20000),  # 400 MB decoded from ~400 KB
        "png_magic_garbage": b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4,
        "jpeg_magic_garbage": b"\xff\xd8\xff\xe0" + b"\x00\x10JFIF" + bytes(200),
        "jpeg_truncated": good[: len(good) // 2],
        "jpeg_no_eoi": good[:-2],
        "gif": other_format("GIF"),
        "bmp": other_format("BMP"),
        "tiff": other_format("TIFF"),
        "webp": other_format("WEBP"),
        "text": b"this is not an image at all",
    }


# ---------------------------------------------------------------------------------------------------- strategies


def strategies(images: dict[str, bytes]):
    """The Hypothesis strategy of hostile cases: ``(kind, build)`` where ``build(next_seq) -> bytes``."""
    from hypothesis import strategies as st

    good_img = jpeg_bytes()
    huge_ints = st.sampled_from([-1, -(2**63), 2**62, 2**62 + 1, 2**63 - 1, 2**64 - 1])  # msgpack's int range
    numbers = st.one_of(st.integers(-(2**63), 2**64 - 1), huge_ints, st.floats(allow_nan=True, allow_infinity=True), st.booleans())
    leaves = st.one_of(st.none(), numbers, st.text(max_size=20), st.binary(max_size=40))
    any_obj = st.recursive(leaves, lambda c: st.one_of(st.lists(c, max_size=4),
                                                       st.dictionaries(st.text(max_size=8), c, max_size=4)),
                           max_leaves=12)

    def frame(seq, image=good_img, intrinsics=None, **extra):
        m = {"type": "frame", "seq": seq, "timestamp": float(seq if isinstance(seq, int) else 0) / 30.0,
             "image": image}
        if intrinsics is not None:
            m["intrinsics"] = intrinsics
        m.update(extra)
        return msgpack.packb(m, use_bin_type=True)

    def deep(n):
        return b"\x91" * n + b"\xc0"  # n nested one-element arrays

    garbage = st.binary(max_size=300).map(lambda b: ("garbage_bytes", lambda s, b=b: b))
    truncated = st.integers(0, 200).map(lambda k: ("truncated_frame", lambda s, k=k: frame(s)[: k]))
    random_obj = any_obj.map(lambda o: ("random_msgpack", lambda s, o=o: msgpack.packb(o, use_bin_type=True)))
    deep_nest = st.sampled_from([100, 1000, 5000, 100000]).map(lambda n: ("deep_nesting", lambda s, n=n: deep(n)))
    random_map = st.dictionaries(st.sampled_from(["type", "seq", "timestamp", "image", "intrinsics", "extra", ""]),
                                 any_obj, max_size=6).map(
        lambda d: ("random_frame_fields", lambda s, d=d: msgpack.packb({"type": "frame", **d}, use_bin_type=True)))
    wrong_types = st.fixed_dictionaries({
        "seq": st.one_of(st.just(None), numbers, st.text(max_size=5)),
        "timestamp": st.one_of(numbers, st.text(max_size=5), st.none()),
        "image": st.one_of(st.binary(max_size=50), st.text(max_size=20), st.integers(-(2**63), 2**64 - 1), st.none()),
    }).map(lambda d: ("wrong_types", lambda s, d=d: msgpack.packb({"type": "frame", **d}, use_bin_type=True)))
    unknown = st.dictionaries(st.text(min_size=1, max_size=10).filter(
        lambda k: k not in ("type", "seq", "timestamp", "image", "intrinsics")), any_obj, min_size=1,
        max_size=3).map(lambda x: ("unknown_fields", lambda s, x=x: frame(s, **x)))
    lies = st.sampled_from(sorted(images)).map(lambda name: (f"image:{name}", lambda s, n=name: frame(s, images[n])))
    bad_k = st.one_of(
        st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4),
        st.sampled_from([[-60.0, 60.0, 31.5, 23.5], [0.0, 60.0, 31.5, 23.5], [60.0, 60.0, -500.0, 23.5],
                         [60.0, 60.0, 31.5, 1e9], [60.0, 60.0, 64.0, 48.0], [1e308, 1e308, 31.5, 23.5],
                         [60.0, 60.0], [60.0, 60.0, 31.5, 23.5, 1.0], ["a", 1, 2, 3], [True, 60.0, 31.5, 23.5]]),
        any_obj).map(lambda k: ("intrinsics", lambda s, k=k: frame(s, intrinsics=k)))
    seq_game = st.sampled_from(["gap", "repeat_answered", "decreasing", "huge_valid", "huge_invalid",
                                "negative", "float_seq", "bool_seq"]).map(lambda g: (f"seq:{g}", g))
    return st.one_of(garbage, truncated, random_obj, deep_nest, random_map, wrong_types, unknown, lies, bad_k,
                     seq_game)


# ---------------------------------------------------------------------------------------------------- runner


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


class StreamHarness:
    """One in-process app, sessions and a connection; sends cases and checks the answers."""

    def __init__(self, client, auth: dict):
        from omgs_client import protocol as P

        self.P, self.c, self.auth = P, client, auth
        self.good = jpeg_bytes()
        self.sid = None
        self.ws = None
        self.cm = None
        self.next = 0  # the next new seq
        self.answered: dict[int, dict] = {}  # seq -> first answer (per session)
        self.pose_seqs: set[int] = set()
        self.sessions: list[tuple[str, set[int], dict[int, dict]]] = []
        self.closes: dict[int, int] = {}
        self.kinds: dict[str, int] = {}
        self.cases = 0

    def new_session(self) -> None:
        self.disconnect()
        if self.sid is not None:
            self.sessions.append((self.sid, self.pose_seqs, self.answered))
        r = self.c.post("/v1/sessions", headers=self.auth, json={"intrinsics": {
            "fx": K[0], "fy": K[1], "cx": K[2], "cy": K[3], "width": W, "height": H}})
        assert r.status_code == 201, r.text
        self.sid, self.next, self.pose_seqs, self.answered = r.json()["session_id"], 0, set(), {}

    def connect(self) -> None:
        self.cm = self.c.websocket_connect(f"/v1/sessions/{self.sid}/stream", headers=self.auth)
        self.ws = self.cm.__enter__()
        hello = msgpack.unpackb(self.ws.receive_bytes())
        assert hello["type"] == "hello" and hello["next_seq"] <= self.next, hello
        self.next = max(self.next, hello["next_seq"])

    def disconnect(self) -> None:
        if self.cm is not None:
            try:
                self.cm.__exit__(None, None, None)
            except Exception:  # noqa: BLE001 - the server closed it already
                pass
        self.cm = self.ws = None

    def _recv(self) -> dict:
        from starlette.websockets import WebSocketDisconnect

        try:
            data = self.ws.receive_bytes()
        except WebSocketDisconnect as exc:  # a clean close with a code
            self.closes[exc.code] = self.closes.get(exc.code, 0) + 1
            self.disconnect()
            return {"type": "closed", "code": exc.code}
        m = msgpack.unpackb(data, raw=False)
        self.P.parse_server_message(m)  # every answer is a valid v1 server message
        return m

    def _frame(self, seq: int) -> bytes:
        return msgpack.packb({"type": "frame", "seq": seq, "timestamp": seq / 30.0, "image": self.good},
                             use_bin_type=True)

    def _build(self, case) -> tuple[bytes, str]:
        kind, build = case
        if not kind.startswith("seq:"):
            return build(self.next), kind
        game = build
        last_answered = max(self.answered) if self.answered else None
        if game == "gap":
            return self._frame(self.next + 1000), kind
        if game == "repeat_answered" and last_answered is not None:
            return self._frame(last_answered), kind
        if game == "decreasing" and self.next >= 2:
            return self._frame(self.next - 2), kind
        if game == "huge_valid":
            return self._frame(SEQ_MAX), kind
        if game == "huge_invalid":
            return self._frame(SEQ_MAX + 1), kind
        if game == "negative":
            return self._frame(-5), kind
        if game == "float_seq":
            return msgpack.packb({"type": "frame", "seq": float(self.next), "timestamp": 0.0, "image": self.good}), \
                kind
        if game == "bool_seq":
            return msgpack.packb({"type": "frame", "seq": True, "timestamp": 0.0, "image": self.good}), kind
        return self._frame(self.next), kind

    def _hostile_seq(self, data: bytes) -> int | None:
        """The seq the hostile message carries, if the server would count it as a new seq."""
        try:
            obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
        except Exception:  # noqa: BLE001
            return None
        if not isinstance(obj, dict) or obj.get("type") != "frame":
            return None
        seq = obj.get("seq")
        if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= SEQ_MAX:
            return None
        return seq

    def run_case(self, case) -> None:
        if self.sid is None or self.next > SEQ_MAX:
            self.new_session()
        if self.ws is None:
            self.connect()
        data, kind = self._build(case)
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        seq = self._hostile_seq(data)
        is_end = False
        try:
            is_end = msgpack.unpackb(data, raw=False).get("type") == "end"
        except Exception:  # noqa: BLE001
            pass
        self.ws.send_bytes(data)
        self.cases += 1
        ans = self._recv()
        if is_end:
            assert ans["type"] == "done", ans
            self.disconnect()
            return
        if ans["type"] == "closed":
            assert ans["code"] in (1000, 1001, 1008, 1009, 4401, 4429), ans
            return
        assert ans["type"] in ("pose", "skipped", "error"), ans
        if ans["type"] == "error":
            assert ans["code"] in self.P.ERROR_CODES and ans["code"] != "internal_error", (kind, ans)
        if seq is None:
            assert ans["type"] == "error" and ans["seq"] is None and ans["code"] == "bad_message", (kind, ans)
        else:
            assert ans["seq"] == seq, (kind, seq, ans)
            if seq >= self.next:  # a new seq: consumed, its answer stored
                self.answered[seq] = ans
                self.next = seq + 1
                if ans["type"] == "pose":
                    self.pose_seqs.add(seq)
            elif seq in self.answered:  # an answered seq: the stored answer again, identical
                assert ans == self.answered[seq], (kind, ans, self.answered[seq])
            else:
                assert ans["type"] == "error" and ans["code"] == "non_monotonic_seq", (kind, ans)
        if self.next > SEQ_MAX:
            return
        # the session goes on: a good frame with the next seq is tracked
        good = self.next
        self.ws.send_bytes(self._frame(good))
        a = self._recv()
        assert a["type"] in ("pose", "error") and a.get("seq") == good, (kind, a)
        if a["type"] == "error":  # only the resolution the session locked on (a lying image decoded first)
            assert a["code"] in ("resolution_changed", "frame_rejected"), (kind, a)
        else:
            self.pose_seqs.add(good)
        self.answered[good] = a
        self.next = good + 1

    def check_store(self, manager) -> dict:
        """Each session's log: exactly the pose-answered frames, stored answers equal to those sent."""
        self.disconnect()
        sessions = self.sessions + [(self.sid, self.pose_seqs, self.answered)]
        stored_frames = 0
        for sid, poses, answered in sessions:
            if sid is None:
                continue
            sess = manager.lookup(manager.get_owner_for_tests(sid), sid) if hasattr(manager, "get_owner_for_tests") \
                else next(s for s in manager.all() if s.id == sid)
            seqs = {seq for _, seq, _ in sess.store.frames_from(0)}
            assert seqs == poses, f"frames stored {sorted(seqs)[:10]} != frames answered with a pose " \
                                  f"{sorted(poses)[:10]}"
            stored_frames += len(seqs)
            for seq, ans in answered.items():
                stored = sess.store.answer(seq)
                assert stored is not None and msgpack.unpackb(stored.answer, raw=False) == ans, seq
        return {"sessions": len([s for s in sessions if s[0]]), "frames_stored": stored_frames}


def run_cases(client, auth: dict, manager, *, cases: int, seed: int = 0, images=None, rss_limit_mb: float = 400.0,
              log=None) -> dict:
    """Run ``cases`` Hypothesis cases through one harness; returns counts. Raises on the first failing case."""
    import hypothesis
    from hypothesis import HealthCheck, Phase, given, settings

    images = images if images is not None else lying_images()
    h = StreamHarness(client, auth)
    rss0 = rss_mb()
    rss = [rss0]
    t0 = time.monotonic()

    @settings(max_examples=cases, deadline=None, database=None, suppress_health_check=list(HealthCheck),
              phases=[Phase.explicit, Phase.generate], derandomize=False)
    @hypothesis.seed(seed)
    @given(case=strategies(images))
    def run(case):
        h.run_case(case)
        if h.cases % 25 == 0:
            rss.append(rss_mb())

    try:
        run()
    finally:
        h.disconnect()
    rss.append(rss_mb())
    stored = h.check_store(manager)
    out = {"cases": h.cases, "kinds": dict(sorted(h.kinds.items())), "closes": h.closes,
           "frames_acknowledged": sum(len(p) for _, p, _ in h.sessions) + len(h.pose_seqs), **stored,
           "rss_mb_start": round(rss0, 1), "rss_mb_max": round(max(rss), 1), "rss_mb_end": round(rss[-1], 1),
           "seconds": round(time.monotonic() - t0, 1)}
    assert max(rss) - rss0 < rss_limit_mb, f"RSS grew {max(rss) - rss0:.0f} MiB over the run"
    return out


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fuzz_stream.json"))
    p.add_argument("--notes", default="")
    args = p.parse_args(argv)
    import tempfile

    sys.path.insert(0, str(ROOT))
    from fastapi.testclient import TestClient
    from omgs_server.app import create_app
    from omgs_server.settings import ServerSettings

    from omgs_engine import system
    from tests.server.fake_engine import FakeSlamSystem

    system.SlamSystem = FakeSlamSystem
    with tempfile.TemporaryDirectory(prefix="omgs-fuzz-stream-") as tmp:
        s = ServerSettings(data_dir=Path(tmp) / "data", api_keys="fuzz-key", fsync=False, max_fps=100000, max_sessions=256,
                           **LIMITS)
        with TestClient(create_app(s)) as c:
            res = run_cases(c, {"Authorization": "Bearer fuzz-key"}, c.app.state.manager, cases=args.cases,
                            seed=args.seed)
    out = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": _commit(),
           "machine": f"{platform.node()} {platform.machine()}", "python": platform.python_version(),
           "command": "python scripts/fuzz_stream.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "seed": args.seed, "notes": args.notes, "engine": "fake (tests/server/fake_engine.py)", **res}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
