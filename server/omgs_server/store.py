"""Per-session persistence in the data directory: nothing acknowledged is lost.

``DATA_DIR/sessions/<session_id>/``
    ``stream.log``    append-only, the source of truth: one record per answered seq, holding the answer as sent and,
                      for frames given to the engine, the WebSocket message exactly as received. Record:
                      ``b"OMGS"``, ``<qqiii`` (seq, engine frame index or -1, len kind, len answer, len message),
                      kind, answer, message.
    ``meta.sqlite``   SQLite (WAL): the session's description (``meta``) and an index of the log (``answers``: seq,
                      kind, answer, frame index, where the message lies in the log, where the record ends).
    ``checkpoints/ckpt-<frames>/``  engine checkpoints covering the first ``<frames>`` engine frames, written into
                      ``checkpoints/.tmp-*`` and renamed into place (atomic); older ones are removed after.

Per answer: append the record to ``stream.log`` and fsync it (one fsync), then commit the index row (SQLite
``synchronous=NORMAL``: no fsync); only then the answer goes out. When the store is opened, complete log records that
the index lacks (a crash, or a power cut that rolled SQLite back) are indexed again, and a torn record at the end is
cut off.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sqlite3
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SESSION_ID_RE = re.compile(r"^[A-Za-z0-9_-]{16,64}$")
_MAGIC = b"OMGS"
_HEAD = struct.Struct("<qqiii")


def session_dir(data_dir: Path, session_id: str) -> Path:
    """The folder of a session; refuses any id that is not a plain token (no path from a request leaves data_dir)."""
    if not SESSION_ID_RE.match(session_id):
        raise ValueError(f"not a session id: {session_id!r:.80}")
    root = (data_dir / "sessions").resolve()
    d = (root / session_id).resolve()
    if d.parent != root:
        raise ValueError("session path escapes the data directory")
    return d


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass
class StoredAnswer:
    seq: int
    kind: str
    answer: bytes  # msgpack, as sent


class SessionStore:
    """The on-disk state of one session. Thread-safe (one SQLite connection behind a lock)."""

    def __init__(self, directory: Path, fsync: bool = True, create: bool = False):
        self.dir = directory
        self.fsync = fsync
        if create:
            directory.mkdir(parents=True, exist_ok=False)
            (directory / "checkpoints").mkdir()
        self._lock = threading.Lock()
        self._db = sqlite3.connect(directory / "meta.sqlite", check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")  # the log carries durability; the index can be rebuilt
        self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
        self._db.execute("CREATE TABLE IF NOT EXISTS answers (seq INTEGER PRIMARY KEY, kind TEXT NOT NULL, "
                         "answer BLOB NOT NULL, frame_index INTEGER, log_offset INTEGER, log_length INTEGER, "
                         "record_end INTEGER NOT NULL)")
        self._db.execute("CREATE UNIQUE INDEX IF NOT EXISTS answers_frame ON answers(frame_index) "
                         "WHERE frame_index IS NOT NULL")
        self._log_path = directory / "stream.log"
        if create:
            self._log_path.touch()
            _fsync_dir(directory)
        self._recover_log()
        self._log = open(self._log_path, "ab")

    # ------------------------------------------------------------------------------------------------ meta

    def set_meta(self, **values: Any) -> None:
        with self._lock:
            self._db.execute("BEGIN")
            for k, v in values.items():
                self._db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (k, json.dumps(v)))
            self._db.execute("COMMIT")

    def meta(self) -> dict[str, Any]:
        with self._lock:
            rows = self._db.execute("SELECT key, value FROM meta").fetchall()
        return {k: json.loads(v) for k, v in rows}

    # ------------------------------------------------------------------------------------------------ answers

    def _recover_log(self) -> None:
        """Index complete log records the index lacks; cut a torn record at the end."""
        with self._lock:
            end = int(self._db.execute("SELECT MAX(record_end) FROM answers").fetchone()[0] or 0)
        size = self._log_path.stat().st_size
        if size <= end:
            return
        rows, good = [], end
        with open(self._log_path, "rb") as f:
            f.seek(end)
            data = f.read()
        pos = 0
        while pos + 4 + _HEAD.size <= len(data) and data[pos:pos + 4] == _MAGIC:
            seq, idx, nk, na, nm = _HEAD.unpack_from(data, pos + 4)
            body = pos + 4 + _HEAD.size
            stop = body + nk + na + nm
            if min(nk, na, nm) < 0 or stop > len(data):
                break
            kind = data[body:body + nk].decode()
            answer = data[body + nk:body + nk + na]
            msg_off = end + body + nk + na
            rows.append((seq, kind, answer, None if idx < 0 else idx, msg_off if nm else None, nm if nm else None,
                         end + stop))
            pos = stop
            good = end + stop
        with self._lock:
            self._db.execute("BEGIN")
            self._db.executemany("INSERT OR IGNORE INTO answers(seq, kind, answer, frame_index, log_offset, "
                                 "log_length, record_end) VALUES (?, ?, ?, ?, ?, ?, ?)", rows)
            self._db.execute("COMMIT")
        if good < size:
            with open(self._log_path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())

    def record(self, seq: int, kind: str, answer: bytes, frame_index: int | None = None,
               message: bytes | None = None) -> None:
        """Store one answer (and, for an engine frame, its message as received) durably."""
        k = kind.encode()
        m = message or b""
        head = _MAGIC + _HEAD.pack(seq, -1 if frame_index is None else frame_index, len(k), len(answer), len(m))
        with self._lock:
            self._log.write(head + k + answer + m)
            self._log.flush()
            if self.fsync:
                os.fdatasync(self._log.fileno())
            end = self._log.tell()
            msg_off = end - len(m) if message is not None else None
            self._db.execute("INSERT INTO answers(seq, kind, answer, frame_index, log_offset, log_length, "
                             "record_end) VALUES (?, ?, ?, ?, ?, ?, ?)",
                             (seq, kind, answer, frame_index, msg_off, len(m) if message is not None else None, end))

    def answer(self, seq: int) -> StoredAnswer | None:
        with self._lock:
            row = self._db.execute("SELECT seq, kind, answer FROM answers WHERE seq = ?", (seq,)).fetchone()
        return None if row is None else StoredAnswer(row[0], row[1], bytes(row[2]))

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT kind, COUNT(*) FROM answers GROUP BY kind").fetchall()
            last = self._db.execute("SELECT MAX(seq), MAX(frame_index) FROM answers").fetchone()
        c = {k: n for k, n in rows}
        return {"pose": c.get("pose", 0), "skipped": c.get("skipped", 0), "error": c.get("error", 0),
                "last_seq": -1 if last[0] is None else int(last[0]),
                "frames_pushed": 0 if last[1] is None else int(last[1]) + 1}

    def frames_from(self, frame_index: int) -> Iterator[tuple[int, int, bytes]]:
        """(frame index, seq, message as received) of engine frames from ``frame_index`` on, in order."""
        with self._lock:
            rows = self._db.execute("SELECT frame_index, seq, log_offset, log_length FROM answers WHERE frame_index "
                                    ">= ? ORDER BY frame_index", (frame_index,)).fetchall()
        with open(self._log_path, "rb") as f:
            for idx, seq, off, length in rows:
                f.seek(off)
                data = f.read(length)
                if len(data) != length:
                    raise OSError(f"stream.log is short at frame {idx} (seq {seq})")
                yield idx, seq, data

    # ------------------------------------------------------------------------------------------------ checkpoints

    @property
    def checkpoints_dir(self) -> Path:
        return self.dir / "checkpoints"

    def write_checkpoint(self, frames: int, save) -> Path:
        """``save(tmp_dir)`` writes the engine state; the folder becomes ``ckpt-<frames>`` atomically."""
        tmp = self.checkpoints_dir / f".tmp-{frames:010d}-{time.monotonic_ns()}"
        save(tmp)
        (tmp / "server.json").write_text(json.dumps({"frames": frames, "time": time.time()}))
        if self.fsync:
            for p in tmp.iterdir():
                with open(p, "rb") as f:
                    os.fsync(f.fileno())
            _fsync_dir(tmp)
        final = self.checkpoints_dir / f"ckpt-{frames:010d}"
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        if self.fsync:
            _fsync_dir(self.checkpoints_dir)
        for old in self.checkpoints_dir.iterdir():
            if old != final:
                shutil.rmtree(old, ignore_errors=True)
        return final

    def latest_checkpoint(self) -> tuple[int, Path] | None:
        best = None
        for p in self.checkpoints_dir.glob("ckpt-*"):
            if not (p / "server.json").is_file():
                continue
            n = json.loads((p / "server.json").read_text())["frames"]
            if best is None or n > best[0]:
                best = (int(n), p)
        return best

    # ------------------------------------------------------------------------------------------------ life

    def close(self) -> None:
        with self._lock:
            try:
                self._log.close()
            finally:
                self._db.close()

    def remove(self) -> None:
        self.close()
        shutil.rmtree(self.dir, ignore_errors=True)
