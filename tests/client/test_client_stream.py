"""The frame streamer against an in-test contract server on loopback: one answer per frame, flow control, reconnect
with resend (nothing lost, nothing answered twice), typed refusals."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from client_fake_server import FakeStreamServer
from omgs_client.errors import AuthError, NotFound
from omgs_client.stream import AsyncFrameStreamer, FrameError, FrameStreamer, Pose, stream_url


def _frames(n: int, h: int = 24, w: int = 32) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def test_stream_url():
    assert stream_url("http://127.0.0.1:8000", "abc") == "ws://127.0.0.1:8000/v1/sessions/abc/stream"
    assert stream_url("https://h/api/", "s") == "wss://h/api/v1/sessions/s/stream"
    with pytest.raises(ValueError):
        stream_url("ftp://h", "s")


def test_sync_stream_one_answer_per_frame_and_window():
    with FakeStreamServer(window=3, delay_s=0.005) as srv:
        got = []
        with FrameStreamer(srv.url("s1"), window=8, on_answer=got.append) as st:
            assert st.hello.window == 3 and st.next_seq == 0
            answers = list(st.stream(_frames(20)))
            assert st.done is not None and st.done.next_seq == 20
        s = srv.sessions["s1"]
        assert [a.seq for a in answers] == list(range(20))
        assert [a.seq for a in got] == list(range(20))
        assert s.max_in_flight <= 3  # the server's window, not the client's larger one
        assert answers[0].T_wc is None and answers[0].status == "initializing"
        assert isinstance(answers[3], Pose) and answers[3].T_wc.shape == (4, 4) and answers[3].T_wc[0, 3] == 0.03
        assert st.stats.answered == 20 and st.stats.pending == 0 and st.stats.keyframes == 4


def test_frame_error_is_an_answer_and_the_stream_goes_on():
    with FakeStreamServer(window=4) as srv:
        srv.session("s").reject_seq = {2}
        with FrameStreamer(srv.url("s")) as st:
            answers = list(st.stream(_frames(5)))
    assert [a.kind for a in answers] == ["pose", "pose", "error", "pose", "pose"]
    assert isinstance(answers[2], FrameError) and answers[2].code == "corrupt_image"


@pytest.mark.parametrize("drops", [{7}, {3, 11, 12}])
def test_server_side_drop_reconnects_and_loses_nothing(drops):
    """The server aborts the TCP link with frames in flight (some answered and stored but never delivered)."""
    with FakeStreamServer(window=4, delay_s=0.002) as srv:
        srv.session("s").drop_after_received = set(drops)
        with FrameStreamer(srv.url("s"), backoff=(0.02, 0.1)) as st:
            answers = list(st.stream(_frames(30), timeout=20))
        s = srv.sessions["s"]
    assert sorted(a.seq for a in answers) == list(range(30))  # every frame answered, exactly once
    assert len(answers) == 30
    assert sorted(s.processed) == list(range(30)) and len(s.processed) == 30  # none processed twice
    assert st.stats.reconnects >= 1 and s.connections >= 2
    assert st.stats.resent >= 1


def test_client_side_abort_mid_stream_async():
    async def main():
        with FakeStreamServer(window=4, delay_s=0.003) as srv:
            st = AsyncFrameStreamer(srv.url("a"), backoff=(0.02, 0.1))
            answers = []
            st.add_callback(answers.append)
            await st.connect()
            for i, img in enumerate(_frames(25)):
                await st.send(img, timestamp=i / 30)
                if i in (5, 14):
                    st._abort_connection()
            done = await st.end(timeout=20)
            await st.close()
            return answers, done, st, srv.sessions["a"]

    answers, done, st, s = asyncio.run(main())
    assert sorted(a.seq for a in answers) == list(range(25))
    assert len(s.processed) == 25 and sorted(s.processed) == list(range(25))
    assert done.next_seq == 25 and st.stats.reconnects == 2
    assert abs(next(a for a in answers if a.seq == 10).timestamp - 10 / 30) < 1e-9


def test_resume_takes_next_seq_from_hello():
    with FakeStreamServer(window=4) as srv:
        frames = _frames(10)
        with FrameStreamer(srv.url("r")) as st:
            for f in frames[:6]:
                st.send(f)
            st.wait_answered(timeout=10)
        # a second streamer (a resumed upload) starts where the session is
        with FrameStreamer(srv.url("r")) as st2:
            assert st2.next_seq == 6
            answers = list(st2.stream(frames[6:]))
        assert [a.seq for a in answers] == [6, 7, 8, 9]
        assert srv.sessions["r"].processed == list(range(10))


def test_refusals_are_typed():
    with FakeStreamServer() as srv:
        srv.session("gone").http_refusal = (404, b'{"detail": {"code": "session_not_found", "message": "no such"}}')
        with pytest.raises(NotFound) as ei:
            FrameStreamer(srv.url("gone")).connect()
        assert ei.value.code == "session_not_found" and ei.value.message == "no such" and ei.value.status == 404
        srv.session("key").close_code = 4401
        with pytest.raises(AuthError):
            FrameStreamer(srv.url("key")).connect()


def test_send_checks():
    with FakeStreamServer() as srv:
        with FrameStreamer(srv.url("c")) as st:
            with pytest.raises(ValueError, match="JPEG or PNG"):
                st.send(b"not an image")
            with pytest.raises(ValueError, match="shape"):
                st.send(np.zeros((4, 4, 2), np.uint8))
            st.send(_frames(1)[0], seq=5)
            with pytest.raises(ValueError, match="not above"):
                st.send(_frames(1)[0], seq=5)
            st.end(timeout=10)


def test_network_cut_through_proxy_loses_nothing():
    """A loopback proxy between client and server resets the TCP link twice mid-stream."""
    from client_live_server import CuttableProxy

    with FakeStreamServer(window=4, delay_s=0.004) as srv:
        proxy = CuttableProxy(srv.port)
        try:
            url = f"ws://127.0.0.1:{proxy.port}/v1/sessions/p/stream"
            with FrameStreamer(url, backoff=(0.02, 0.1)) as st:
                answers = []
                for i, img in enumerate(_frames(30)):
                    st.send(img, i / 30)
                    answers += st.poll_answers()
                    if i in (8, 20):
                        proxy.cut()
                st.send_end()
                answers += list(st.answers(timeout=20))
            cuts, accepted = proxy.cuts, proxy.accepted
        finally:
            proxy.close()
        s = srv.sessions["p"]
    assert sorted(a.seq for a in answers) == list(range(30)) and len(answers) == 30
    assert sorted(s.processed) == list(range(30))
    assert cuts == 2 and accepted >= 3 and st.stats.reconnects >= 2


def test_async_stream_iterates_answers_until_done():
    async def frames():
        for i, img in enumerate(_frames(12)):
            yield img, i * 0.1

    async def main():
        with FakeStreamServer(window=3, delay_s=0.002) as srv:
            async with AsyncFrameStreamer(srv.url("it")) as st:
                got = [a async for a in st.stream(frames())]
                return got, st.done

    got, done = asyncio.run(main())
    assert [a.seq for a in got] == list(range(12)) and done.next_seq == 12
    assert got[5].timestamp == pytest.approx(0.5)


def test_backoff_delays_are_jittered_bounded_and_reproducible():
    import random

    from omgs_client.stream import Backoff

    b = Backoff(0.1, 3.0, rng=random.Random(7))
    episode = [d for d, _ in zip(b.delays(), range(200))]
    assert all(0.05 <= d <= 3.0 for d in episode)  # within [base / 2, cap]
    steps = [min(3.0, 0.1 * 2**n) for n in range(200)]
    assert all(s / 2 <= d <= s for d, s in zip(episode, steps))  # each in [step / 2, step]: growth kept
    assert len(set(episode)) == 200  # jittered: no two delays alike, capped ones included
    assert sum(episode[:12]) >= sum(steps[:12]) / 2  # 12 attempts keep at least half the unjittered window
    # two clients with different draws do not retry at the same instants; one seed gives the same delays
    firsts = [next(Backoff(0.1, 3.0, rng=random.Random(s)).delays()) for s in range(20)]
    assert len(set(firsts)) == 20
    again = Backoff(0.1, 3.0, rng=7)
    assert [d for d, _ in zip(again.delays(), range(200))] == episode
    assert Backoff.of((0.02, 0.1)).cap == 0.1 and Backoff.of(b) is b
    with pytest.raises(ValueError):
        Backoff(0.5, 0.1)


def test_reconnect_waits_the_backoff_delays():
    """A reconnect episode sleeps exactly the delays its Backoff draws, one before each attempt."""
    import random

    from omgs_client.stream import Backoff

    class Recording(Backoff):
        def delays(self):
            for d in super().delays():
                self.drawn.append(d)
                yield d

    backoff = Recording(0.01, 0.05, rng=random.Random(1))
    backoff.drawn = []
    with FakeStreamServer(window=4, delay_s=0.002) as srv:
        srv.session("s").drop_after_received = {3, 9}
        with FrameStreamer(srv.url("s"), backoff=backoff) as st:
            answers = list(st.stream(_frames(15), timeout=20))
    assert sorted(a.seq for a in answers) == list(range(15))
    assert st.stats.reconnects == 2 and len(backoff.drawn) >= 2
    assert all(0.005 <= d <= 0.05 for d in backoff.drawn)


def test_pending_frames_bookkeeping():
    from omgs_client.stream import PendingFrames

    p = PendingFrames()
    for seq in (3, 4, 7):
        p.add(seq, b"f%d" % seq)
    assert p.seqs() == [3, 4, 7] and list(p.packed()) == [b"f3", b"f4", b"f7"] and len(p) == 3
    with pytest.raises(ValueError, match="not above"):
        p.add(7, b"again")  # a seq is sent once, in increasing order
    assert p.answer(4) and not p.answer(4)  # the second answer for a seq is a duplicate
    assert 4 not in p and p.seqs() == [3, 7] and p.get(4) is None
    assert p.try_resend(3, max_tries=2) and p.try_resend(3, max_tries=2) and not p.try_resend(3, max_tries=2)
    assert not p.try_resend(4)  # no longer pending
    assert p.answer(3) and p.answer(7) and len(p) == 0 and p.last_seq == 7
