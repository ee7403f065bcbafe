"""The session store: the append-only log is the source of truth; the SQLite index is rebuilt from it."""

from __future__ import annotations

import sqlite3

from omgs_server.store import SessionStore


def _fill(store: SessionStore, n: int) -> None:
    for i in range(n):
        if i % 3 == 2:
            store.record(i, "skipped", b"skip-%d" % i)
        else:
            store.record(i, "pose", b"pose-%d" % i, frame_index=i - i // 3, message=b"frame-%d" % i * 50)


def test_records_round_trip(tmp_path):
    s = SessionStore(tmp_path / "s", fsync=True, create=True)
    _fill(s, 9)
    assert s.answer(4).answer == b"pose-4" and s.answer(5).kind == "skipped" and s.answer(99) is None
    frames = list(s.frames_from(2))
    assert [(i, seq) for i, seq, _ in frames] == [(2, 3), (3, 4), (4, 6), (5, 7)]
    assert frames[0][2] == b"frame-3" * 50
    c = s.counts()
    assert c == {"pose": 6, "skipped": 3, "error": 0, "last_seq": 8, "frames_pushed": 6}
    s.close()


def test_index_rebuilt_from_the_log_and_torn_tail_cut(tmp_path):
    d = tmp_path / "s"
    s = SessionStore(d, fsync=False, create=True)
    _fill(s, 9)
    s.close()
    db = sqlite3.connect(d / "meta.sqlite")  # as if the last commits were rolled back (power cut)
    db.execute("DELETE FROM answers WHERE seq >= 5")
    db.commit()
    db.close()
    size = (d / "stream.log").stat().st_size
    with open(d / "stream.log", "ab") as f:  # a record torn in the middle
        f.write(b"OMGS" + b"\x01" * 10)
    s = SessionStore(d, fsync=False)
    assert s.counts()["last_seq"] == 8 and s.answer(7).answer == b"pose-7"
    assert (d / "stream.log").stat().st_size == size
    assert [seq for _, seq, _ in s.frames_from(0)] == [0, 1, 3, 4, 6, 7]
    s.record(9, "pose", b"pose-9", frame_index=6, message=b"m9")  # appends after the cut
    s.close()
    s = SessionStore(d, fsync=False)
    assert list(s.frames_from(6)) == [(6, 9, b"m9")]
    s.close()
