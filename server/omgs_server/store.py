"""Per-session persistence in the data directory: nothing acknowledged is lost.

``DATA_DIR/sessions/<session_id>/``
    ``stream.log``    append-only, the source of truth: one record per answered seq, holding the answer as sent and,
                      for frames given to the engine, the WebSocket message exactly as received. Record (version 2):
                      ``b"OMG2"``, ``<qqiiiI`` (seq, engine frame index or -1, len kind, len answer, len message,
                      CRC-32 of the 32 bytes before it and of the three fields), kind, answer, message. Version 1
                      records (``b"OMGS"``, ``<qqiii``, no checksum) are still read; new records are version 2.
    ``meta.sqlite``   SQLite (WAL): the session's description (``meta``) and an index of the log (``answers``: seq,
                      kind, answer, frame index, where the message lies in the log, where the record ends).
    ``meta.json``     a copy of ``meta`` (written atomically with it), from which a lost or unreadable index is rebuilt.
    ``checkpoints/ckpt-<frames>/``  engine checkpoints covering the first ``<frames>`` engine frames, written into
                      ``checkpoints/.tmp-*`` and renamed into place (atomic); older ones are removed after. Its
                      ``server.json`` lists every file with its size and CRC-32; a checkpoint that does not match its
                      list is not used.

Per answer: append the record to ``stream.log`` and fsync it (one fsync), then commit the index row (SQLite
``synchronous=NORMAL``: no fsync); only then the answer goes out. A write that fails (disk full, read-only) is undone
(the log is cut back to its last whole record) and raises :class:`StorageError`: the frame is not acknowledged.

Opening a store checks it all (:attr:`SessionStore.recovery` says what was found and lost): every log record is read
and its checksum verified; the log is cut at the first record that is torn (a crash mid-write: never acknowledged,
since the answer goes out after the fsync) or corrupt (kept aside as ``stream.log.damaged-<offset>``), and index rows
past the cut are dropped; complete records the index lacks (a crash, or a power cut that rolled SQLite back) are
indexed again; a missing or unreadable index is rebuilt from ``meta.json`` and the log.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import sqlite3
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import faults

log = logging.getLogger("omgs.server.store")

SESSION_ID_RE = re.compile(r"^[A-Za-z0-9_-]{16,64}$")
_MAGIC_V1 = b"OMGS"
_HEAD_V1 = struct.Struct("<qqiii")
_MAGIC = b"OMG2"
_HEAD = struct.Struct("<qqiiiI")
_CRC_AT = 4 + _HEAD_V1.size  # the CRC field: after the magic and the five length / id fields
LOG_VERSION = 2
DELETED_PREFIX = ".deleted-"


class StorageError(OSError):
    """A write of the store failed (disk full, read-only, I/O error); nothing of it is kept."""


def _crc(head: bytes, body: bytes) -> int:
    return zlib.crc32(body, zlib.crc32(head)) & 0xFFFFFFFF


def encode_record(seq: int, kind: str, answer: bytes, frame_index: int | None, message: bytes) -> bytes:
    k = kind.encode()
    head = _MAGIC + _HEAD_V1.pack(seq, -1 if frame_index is None else frame_index, len(k), len(answer),
                                    len(message))
    body = k + answer + message
    return head + struct.pack("<I", _crc(head, body)) + body


@dataclass
class LogRecord:
    seq: int
    frame_index: int | None
    kind: str
    answer: bytes
    msg_offset: int | None  # where the message lies in the log (None: no message)
    msg_length: int | None
    end: int  # byte offset just past the record


def scan_log(data: bytes, base: int = 0) -> tuple[list[LogRecord], int, str | None]:
    """Parse records from ``data`` (which starts at log offset ``base``): (records, offset past the last good one,
    why parsing stopped before the end: None, 'torn' or 'corrupt: ...')."""
    out: list[LogRecord] = []
    pos, n = 0, len(data)
    while pos < n:
        magic = data[pos:pos + 4]
        if magic == _MAGIC:
            if pos + 4 + _HEAD.size > n:
                return out, base + pos, "torn"
            seq, idx, nk, na, nm, crc = _HEAD.unpack_from(data, pos + 4)
            body = pos + 4 + _HEAD.size
        elif magic == _MAGIC_V1:
            if pos + 4 + _HEAD_V1.size > n:
                return out, base + pos, "torn"
            seq, idx, nk, na, nm = _HEAD_V1.unpack_from(data, pos + 4)
            crc, body = None, pos + 4 + _HEAD_V1.size
        elif n - pos < 4 and (_MAGIC.startswith(magic) or _MAGIC_V1.startswith(magic)):
            return out, base + pos, "torn"
        else:
            return out, base + pos, f"corrupt: no record header at byte {base + pos}"
        if min(nk, na, nm) < 0 or nk > 64:
            return out, base + pos, f"corrupt: impossible lengths in the record at byte {base + pos}"
        stop = body + nk + na + nm
        if stop > n:
            # a length field hit by a bit flip also looks like a record running past the end: the CRC of what is
            # there cannot tell them apart, so a record running past the end is treated as torn
            return out, base + pos, "torn"
        if crc is not None and _crc(data[pos:pos + _CRC_AT], data[body:stop]) != crc:
            return out, base + pos, f"corrupt: checksum mismatch in the record at byte {base + pos} (seq {seq})"
        try:
            kind = data[body:body + nk].decode()
        except UnicodeDecodeError:
            return out, base + pos, f"corrupt: unreadable kind in the record at byte {base + pos}"
        out.append(LogRecord(seq, None if idx < 0 else idx, kind, data[body + nk:body + nk + na],
                             base + body + nk + na if nm else None, nm if nm else None, base + stop))
        pos = stop
    return out, base + pos, None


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
        #: what opening found and repaired (None: the store was whole); see :meth:`_recover`
        self.recovery: dict[str, Any] | None = None
        self._problems: list[str] = []
        self._lock = threading.Lock()
        self._log_path = directory / "stream.log"
        if create:
            directory.mkdir(parents=True, exist_ok=False)
            (directory / "checkpoints").mkdir()
            self._log_path.touch()
            _fsync_dir(directory)
        self._db = self._open_index()
        self._log_fd = -1
        self._recover()
        self._log_fd = os.open(self._log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._end = os.fstat(self._log_fd).st_size  # offset past the last whole record
        if not create and not (directory / "meta.json").is_file():  # a store from before meta.json was kept
            meta = self.meta()
            if meta:
                try:
                    self._write_meta_json(meta)
                except OSError:
                    log.warning("store %s: could not write meta.json", directory.name)

    def _open_index(self) -> sqlite3.Connection:
        """The SQLite index; a missing or unreadable one is set aside and made anew from meta.json (and the log)."""
        path = self.dir / "meta.sqlite"
        if not path.is_file() and not self._log_path.is_file():
            raise FileNotFoundError(f"{self.dir} holds no session (no meta.sqlite, no stream.log)")
        for attempt in (0, 1):
            fresh = not path.is_file()
            if fresh:
                for side in ("meta.sqlite-wal", "meta.sqlite-shm"):  # a WAL without its database is meaningless
                    (self.dir / side).unlink(missing_ok=True)
            try:
                db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
                db.execute("PRAGMA journal_mode=WAL")
                db.execute("PRAGMA synchronous=NORMAL")  # the log carries durability; the index can be rebuilt
                db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
                db.execute("CREATE TABLE IF NOT EXISTS answers (seq INTEGER PRIMARY KEY, kind TEXT NOT NULL, "
                           "answer BLOB NOT NULL, frame_index INTEGER, log_offset INTEGER, log_length INTEGER, "
                           "record_end INTEGER NOT NULL)")
                db.execute("CREATE UNIQUE INDEX IF NOT EXISTS answers_frame ON answers(frame_index) "
                           "WHERE frame_index IS NOT NULL")
                db.execute("SELECT COUNT(*) FROM answers").fetchone()
                n_meta = db.execute("SELECT COUNT(*) FROM meta").fetchone()[0]
            except sqlite3.DatabaseError as exc:
                if attempt:
                    raise
                try:
                    db.close()
                except Exception:  # noqa: BLE001 - a broken connection may fail to close too
                    pass
                aside = path.with_name(f"meta.sqlite.damaged-{int(time.time())}")
                os.replace(path, aside)
                self._problems.append(f"index unreadable ({exc}): set aside as {aside.name}, rebuilt from the log")
                continue
            if fresh or n_meta == 0:
                copy = self._read_meta_json()
                if copy:
                    db.execute("BEGIN")
                    for k, v in copy.items():
                        db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (k, json.dumps(v)))
                    db.execute("COMMIT")
                if fresh and not any("index" in p for p in self._problems) and self._log_path.stat().st_size:
                    self._problems.append("index missing: rebuilt from meta.json and the log")
            return db
        raise AssertionError("unreachable")

    def _read_meta_json(self) -> dict[str, Any] | None:
        try:
            return json.loads((self.dir / "meta.json").read_text())
        except (OSError, ValueError):
            return None

    # ------------------------------------------------------------------------------------------------ meta

    def set_meta(self, **values: Any) -> None:
        """Store keys of the session's description (in SQLite, and atomically in meta.json). Raises StorageError."""
        faults.point("set_meta")
        with self._lock:
            try:
                faults.check_write()
                self._db.execute("BEGIN")
                for k, v in values.items():
                    self._db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (k, json.dumps(v)))
                rows = self._db.execute("SELECT key, value FROM meta").fetchall()
                self._write_meta_json({k: json.loads(v) for k, v in rows})
                self._db.execute("COMMIT")
            except (OSError, sqlite3.Error) as exc:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise StorageError(getattr(exc, "errno", None) or 0, f"could not store the session's description: "
                                   f"{exc}") from exc

    def _write_meta_json(self, meta: dict[str, Any]) -> None:
        tmp = self.dir / "meta.json.tmp"
        with open(tmp, "w") as f:
            f.write(json.dumps(meta))
            f.flush()
            if self.fsync:
                os.fsync(f.fileno())
        os.replace(tmp, self.dir / "meta.json")

    def meta(self) -> dict[str, Any]:
        with self._lock:
            rows = self._db.execute("SELECT key, value FROM meta").fetchall()
        return {k: json.loads(v) for k, v in rows}

    # ------------------------------------------------------------------------------------------------ answers

    def _recover(self) -> None:
        """Verify every log record; cut the log at the first torn or corrupt one; make the index match the log."""
        data = self._log_path.read_bytes() if self._log_path.is_file() else b""
        records, good, why = scan_log(data)
        with self._lock:
            past = self._db.execute("SELECT seq, kind, frame_index FROM answers WHERE record_end > ? ORDER BY seq",
                                    (good,)).fetchall()
            known = {r[0] for r in self._db.execute("SELECT seq FROM answers").fetchall()}
        report: dict[str, Any] = {}
        if why is not None:
            cut = len(data) - good
            if why.startswith("corrupt") or past:
                aside = self._log_path.with_name(f"stream.log.damaged-{good}")
                aside.write_bytes(data[good:])
                self._problems.append(f"stream.log {why}: cut there ({cut} bytes kept as {aside.name})")
            else:
                self._problems.append(f"stream.log ended in a torn record ({cut} bytes, never acknowledged): cut")
            with open(self._log_path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())
        rows = [(r.seq, r.kind, r.answer, r.frame_index, r.msg_offset, r.msg_length, r.end) for r in records
                if r.seq not in known]
        with self._lock:
            self._db.execute("BEGIN")
            if past:
                self._db.execute("DELETE FROM answers WHERE record_end > ?", (good,))
            # a record whose seq or frame index the index holds at another offset is a duplicate: keep the index's
            self._db.executemany("INSERT OR IGNORE INTO answers(seq, kind, answer, frame_index, log_offset, "
                                 "log_length, record_end) VALUES (?, ?, ?, ?, ?, ?, ?)", rows)
            self._db.execute("COMMIT")
        if past:
            seqs = [r[0] for r in past]
            report["answers_lost"] = len(seqs)
            report["frames_lost"] = sum(1 for r in past if r[2] is not None)
            report["seqs_lost"] = [min(seqs), max(seqs)]
            report["note"] = ("these answers were stored (and possibly sent) before the damage; a client resending "
                              "those seqs gets them processed anew")
        if rows and known:
            report["answers_reindexed"] = len(rows)
        if self._problems:
            report["problems"] = list(self._problems)
            report["log_bytes_kept"] = good
            report["time"] = time.time()  # when it was found (the report is kept with the session)
            self.recovery = report
            log.warning("store %s repaired: %s", self.dir.name, "; ".join(self._problems))

    def _undo_tail(self) -> None:
        """Cut the log back to its last whole record (a failed or partial write left bytes after it)."""
        try:
            if os.fstat(self._log_fd).st_size != self._end:
                os.ftruncate(self._log_fd, self._end)
        except OSError:
            log.exception("store %s: could not cut the log back to %d bytes (retried at the next write)",
                          self.dir.name, self._end)

    def record(self, seq: int, kind: str, answer: bytes, frame_index: int | None = None,
               message: bytes | None = None) -> None:
        """Store one answer (and, for an engine frame, its message as received) durably. Raises StorageError (and
        keeps nothing of the record) when a write fails."""
        m = message or b""
        rec = encode_record(seq, kind, answer, frame_index, m)
        with self._lock:
            if os.fstat(self._log_fd).st_size != self._end:  # an earlier failed write left bytes: cut them first
                self._undo_tail()
            try:
                faults.check_write()
                view = memoryview(rec)
                while view:
                    view = view[os.write(self._log_fd, view):]
                faults.point("before_fsync")
                if self.fsync:
                    os.fdatasync(self._log_fd)
                faults.point("after_fsync")
                end = self._end + len(rec)
                msg_off = end - len(m) if message is not None else None
                self._db.execute("INSERT INTO answers(seq, kind, answer, frame_index, log_offset, log_length, "
                                 "record_end) VALUES (?, ?, ?, ?, ?, ?, ?)",
                                 (seq, kind, answer, frame_index, msg_off, len(m) if message is not None else None,
                                  end))
            except (OSError, sqlite3.Error) as exc:
                self._undo_tail()
                raise StorageError(getattr(exc, "errno", None) or 0, f"could not store the answer to seq {seq}: "
                                   f"{exc}") from exc
            self._end = end
        faults.point("after_index")

    def probe(self) -> None:
        """Raise StorageError unless a small write + fsync in the session folder succeeds now (and cut any bytes a
        failed write left in the log)."""
        p = self.dir / ".probe"
        try:
            faults.check_write()
            with self._lock:
                if os.fstat(self._log_fd).st_size != self._end:
                    os.ftruncate(self._log_fd, self._end)
            with open(p, "wb") as f:
                f.write(b"x" * 4096)
                f.flush()
                os.fsync(f.fileno())
            p.unlink()
        except OSError as exc:
            raise StorageError(exc.errno or 0, f"the data directory takes no writes: {exc}") from exc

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

    def write_checkpoint(self, frames: int, save, final: bool = False) -> Path:
        """``save(tmp_dir)`` writes the engine state; the folder becomes ``ckpt-<frames>`` atomically, with a list of
        its files (size, CRC-32) in ``server.json`` (``final``: the state after the session's final refinement)."""
        faults.check_write()
        tmp = self.checkpoints_dir / f".tmp-{frames:010d}-{time.monotonic_ns()}"
        try:
            save(tmp)
            files = {}
            for p in sorted(tmp.rglob("*")):
                if p.is_file():
                    data = p.read_bytes()
                    files[p.relative_to(tmp).as_posix()] = [len(data), zlib.crc32(data) & 0xFFFFFFFF]
                    if self.fsync:
                        with open(p, "rb") as f:
                            os.fsync(f.fileno())
            faults.check_write()
            (tmp / "server.json").write_text(json.dumps({"frames": frames, "time": time.time(), "final": final,
                                                         "files": files}))
            if self.fsync:
                with open(tmp / "server.json", "rb") as f:
                    os.fsync(f.fileno())
                _fsync_dir(tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        faults.point("checkpoint_files")
        final = self.checkpoints_dir / f"ckpt-{frames:010d}"
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        if self.fsync:
            _fsync_dir(self.checkpoints_dir)
        faults.point("checkpoint_rename")
        for old in self.checkpoints_dir.iterdir():
            if old != final:
                shutil.rmtree(old, ignore_errors=True)
        return final

    def checkpoint_problem(self, path: Path) -> str | None:
        """Why the checkpoint folder ``path`` cannot be used (None: whole). Checkpoints written before file lists
        were kept are checked for their server.json only."""
        try:
            info = json.loads((path / "server.json").read_text())
        except (OSError, ValueError) as exc:
            return f"server.json unreadable ({type(exc).__name__})"
        for name, (size, crc) in (info.get("files") or {}).items():
            p = path / name
            if not p.is_file():
                return f"{name} is missing"
            data = p.read_bytes()
            if len(data) != size:
                return f"{name} is {len(data)} bytes, {size} were written"
            if zlib.crc32(data) & 0xFFFFFFFF != crc:
                return f"{name} does not match its checksum"
        return None

    def latest_checkpoint(self, max_frames: int | None = None) -> tuple[int, Path] | None:
        """The whole checkpoint covering the most frames (at most ``max_frames``: the frames the log holds). Each one
        passed over is named in :attr:`checkpoint_problems`."""
        self.checkpoint_problems: list[str] = []
        found = []
        for p in self.checkpoints_dir.glob("ckpt-*"):
            try:
                n = int(json.loads((p / "server.json").read_text())["frames"])
            except (OSError, ValueError, KeyError, TypeError):
                n = None
            found.append((n if n is not None else -1, p))
        for n, p in sorted(found, key=lambda t: -t[0]):
            problem = self.checkpoint_problem(p) if n >= 0 else "server.json unreadable"
            if problem is None and max_frames is not None and n > max_frames:
                problem = f"covers {n} frames, the log holds {max_frames}"
            if problem is None:
                return n, p
            self.checkpoint_problems.append(f"checkpoint {p.name} not used: {problem}")
        return None

    # ------------------------------------------------------------------------------------------------ life

    def close(self) -> None:
        with self._lock:
            try:
                if self._log_fd >= 0:
                    os.close(self._log_fd)
                    self._log_fd = -1
            finally:
                self._db.close()

    def remove(self) -> None:
        """Close and delete the session's folder: renamed aside first (atomic), so a crash midway leaves nothing
        that a restart could take for a session (``open`` removes what is left)."""
        self.close()
        aside = self.dir.with_name(f"{DELETED_PREFIX}{self.dir.name}-{time.monotonic_ns()}")
        try:
            os.replace(self.dir, aside)
            _fsync_dir(self.dir.parent)
        except FileNotFoundError:
            return
        faults.point("delete_renamed")
        shutil.rmtree(aside, ignore_errors=True)
