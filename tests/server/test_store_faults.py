"""Torn and corrupted storage, in process: the log's last record cut at every byte offset, one flipped bit at every
byte of a record, a checkpoint missing a file, the SQLite index deleted or garbage, logs of the first format. Each is
detected, the store opens to its last good state and says what was lost."""

from __future__ import annotations

import json
import shutil
import struct
import zlib

import pytest

from omgs_server.store import SessionStore, encode_record, scan_log

N = 8  # records: 0..7, every third a skip (no message), the rest engine frames


def _fill(store: SessionStore, seqs) -> None:
    for i in seqs:
        if i % 3 == 2:
            store.record(i, "skipped", b"skip-%d" % i)
        else:
            store.record(i, "pose", b"pose-%d" % i, frame_index=i - i // 3, message=b"frame-%d|" % i * 12)


def _made(tmp_path, fsync=False):
    d = tmp_path / "s"
    s = SessionStore(d, fsync=fsync, create=True)
    s.set_meta(owner="o", mode="upload")
    _fill(s, range(N - 1))
    s.close()
    index_before_last = (d / "meta.sqlite").read_bytes()
    start_last = (d / "stream.log").stat().st_size
    s = SessionStore(d, fsync=fsync)
    _fill(s, [N - 1])
    s.close()
    return d, index_before_last, start_last


def _reset(d, index: bytes, log: bytes) -> None:
    for p in d.glob("meta.sqlite*"):
        p.unlink()
    for p in d.glob("stream.log.damaged-*"):
        p.unlink()
    (d / "meta.sqlite").write_bytes(index)
    (d / "stream.log").write_bytes(log)


def _expect_prefix(s: SessionStore, n_records: int) -> None:
    c = s.counts()
    assert c["last_seq"] == n_records - 1
    frames = list(s.frames_from(0))
    want = [i for i in range(n_records) if i % 3 != 2]
    assert [seq for _, seq, _ in frames] == want
    assert all(raw == b"frame-%d|" % seq * 12 for _, seq, raw in frames)


def test_last_record_cut_at_every_byte_offset(tmp_path):
    """A crash mid-append: the index never had the torn record (its row is committed after the fsync), so nothing
    acknowledged is lost; the torn bytes are cut and the next record goes right after the last whole one."""
    d, index, start = _made(tmp_path)
    full = (d / "stream.log").read_bytes()
    rec_len = len(full) - start
    assert rec_len > 100
    for k in range(rec_len + 1):
        _reset(d, index, full[:start + k])
        s = SessionStore(d, fsync=False)
        try:
            if k in (0, rec_len):  # nothing torn: 7 records, or the whole 8th (indexed again from the log)
                assert s.recovery is None or "problems" not in s.recovery, (k, s.recovery)
                _expect_prefix(s, N - 1 if k == 0 else N)
                continue
            assert s.recovery is not None and "torn" in s.recovery["problems"][0], (k, s.recovery)
            assert "answers_lost" not in s.recovery  # the torn record was never acknowledged
            assert (d / "stream.log").stat().st_size == start
            _expect_prefix(s, N - 1)
            s.record(N - 1, "pose", b"again", frame_index=N - 1 - (N - 1) // 3, message=b"frame-%d|" % (N - 1) * 12)
        finally:
            s.close()
        s = SessionStore(d, fsync=False)  # the record appended after the cut reads back whole
        assert s.recovery is None and s.answer(N - 1).answer == b"again"
        _expect_prefix(s, N)
        s.close()


def test_one_flipped_bit_in_a_record_is_detected_at_every_byte(tmp_path):
    """A flipped bit anywhere in record 4 (header, lengths, checksum, kind, answer, message): detected; the log is
    cut at that record (kept aside), and the report names what was lost: the answers from that record on."""
    d, _, _ = _made(tmp_path)
    log = (d / "stream.log").read_bytes()
    records, end, why = scan_log(log)
    assert why is None and end == len(log) and len(records) == N
    k = 4
    start = records[k - 1].end
    pristine = tmp_path / "pristine"
    shutil.copytree(d, pristine)
    tried = 0
    for byte in range(start, records[k].end):
        shutil.rmtree(d)
        shutil.copytree(pristine, d)
        damaged = bytearray(log)
        damaged[byte] ^= 1 << (byte % 8)
        (d / "stream.log").write_bytes(bytes(damaged))
        s = SessionStore(d, fsync=False)
        try:
            r = s.recovery
            assert r is not None and r["log_bytes_kept"] == start, (byte, r)
            assert r["answers_lost"] == N - k and r["seqs_lost"] == [k, N - 1], (byte, r)
            assert r["frames_lost"] == sum(1 for i in range(k, N) if i % 3 != 2)
            assert (d / "stream.log").stat().st_size == start
            assert (d / f"stream.log.damaged-{start}").read_bytes() == bytes(damaged[start:])
            _expect_prefix(s, k)
        finally:
            s.close()
        tried += 1
    assert tried == records[k].end - start


def test_index_deleted_or_garbage_is_rebuilt_from_the_log_and_meta_json(tmp_path):
    d, _, _ = _made(tmp_path)
    s = SessionStore(d, fsync=False)
    answers = {i: s.answer(i).answer for i in range(N)}
    s.close()
    for damage in ("deleted", "garbage"):
        for p in d.glob("meta.sqlite*"):
            p.unlink()
        if damage == "garbage":
            (d / "meta.sqlite").write_bytes(b"not a database at all " * 200)
        s = SessionStore(d, fsync=False)
        try:
            assert s.meta() == {"owner": "o", "mode": "upload"}
            assert {i: s.answer(i).answer for i in range(N)} == answers
            _expect_prefix(s, N)
            assert s.recovery is not None and "index" in s.recovery["problems"][0], s.recovery
            assert "answers_lost" not in s.recovery
        finally:
            s.close()
    assert list(d.glob("meta.sqlite.damaged-*"))  # the garbage is kept aside, not deleted


def test_first_format_logs_are_read_and_appended_to(tmp_path):
    """A log written before records had checksums (magic OMGS, no CRC) reads as before; new records are version 2."""
    d = tmp_path / "old"
    d.mkdir()
    (d / "checkpoints").mkdir()
    head = struct.Struct("<qqiii")
    old = b""
    for i in range(3):
        kind, ans, msg = b"pose", b"pose-%d" % i, b"frame-%d|" % i * 12
        old += b"OMGS" + head.pack(i, i, len(kind), len(ans), len(msg)) + kind + ans + msg
    (d / "stream.log").write_bytes(old + b"OMGS" + b"\x00" * 5)  # and a torn tail
    (d / "meta.json").write_text(json.dumps({"owner": "o"}))
    s = SessionStore(d, fsync=False)
    assert s.meta() == {"owner": "o"} and s.counts()["last_seq"] == 2
    assert [raw for _, _, raw in s.frames_from(0)] == [b"frame-%d|" % i * 12 for i in range(3)]
    s.record(3, "pose", b"pose-3", frame_index=3, message=b"m3")
    s.close()
    data = (d / "stream.log").read_bytes()
    assert data[:len(old)] == old and data[len(old):len(old) + 4] == b"OMG2"
    records, end, why = scan_log(data)
    assert why is None and [r.seq for r in records] == [0, 1, 2, 3] and end == len(data)


def test_record_checksum_covers_header_and_body():
    rec = encode_record(5, "pose", b"ans", 2, b"msg")
    assert rec[:4] == b"OMG2"
    crc = struct.unpack_from("<I", rec, 32)[0]  # after the magic and <qqiii
    assert crc == zlib.crc32(rec[36:], zlib.crc32(rec[:32])) & 0xFFFFFFFF


def _save_two_files(d):
    d.mkdir(parents=True)
    (d / "state.bin").write_bytes(b"s" * 1000)
    (d / "more.json").write_text("{}")


@pytest.mark.parametrize("damage", ["missing", "truncated", "flipped", "no_server_json"])
def test_checkpoint_folder_missing_a_file_is_not_used(tmp_path, damage):
    d, _, _ = _made(tmp_path)
    s = SessionStore(d, fsync=True)
    ck = s.write_checkpoint(5, _save_two_files)
    assert s.latest_checkpoint() == (5, ck) and s.checkpoint_problem(ck) is None
    if damage == "missing":
        (ck / "state.bin").unlink()
    elif damage == "truncated":
        (ck / "state.bin").write_bytes(b"s" * 10)
    elif damage == "flipped":
        (ck / "state.bin").write_bytes(b"s" * 999 + b"t")
    else:
        (ck / "server.json").unlink()
    assert s.latest_checkpoint() is None
    assert len(s.checkpoint_problems) == 1 and "ckpt-0000000005" in s.checkpoint_problems[0]
    s.close()


def test_checkpoint_covering_more_frames_than_the_log_is_not_used(tmp_path):
    """After the log was cut (damage), a checkpoint past its end would hold frames the log no longer has."""
    d, _, _ = _made(tmp_path)
    s = SessionStore(d, fsync=False)
    s.write_checkpoint(5, _save_two_files)
    assert s.latest_checkpoint(max_frames=5) is not None
    assert s.latest_checkpoint(max_frames=4) is None and "the log holds 4" in s.checkpoint_problems[0]
    s.close()
