"""Fault injection for the reliability tests: crash points (kill -9 of the process itself) and write errors.

Crash points: ``OMGS_FAULT=NAME:N[,NAME:N...]`` makes the process SIGKILL itself the N-th time it reaches point
``NAME`` (no cleanup, no flush: what a kill -9 or a power cut of the process leaves). The points, in the order a frame,
a checkpoint, a finalize, a delete and a restore reach them:

==================  ====================================================================================
``before_fsync``    a frame's log record written, not yet fsynced
``after_fsync``     the record fsynced, its index row not yet committed
``after_index``     the record and its index row stored, the answer not yet queued
``before_send``     the answer about to be sent on the WebSocket
``checkpoint_files`` a checkpoint's files written in its temporary folder, not yet renamed into place
``checkpoint_rename`` the checkpoint renamed into place, older ones not yet removed
``finalize_finish`` finalize: the engine's final refinement done, state 'ready' not yet stored
``finalize_stored`` finalize: state 'ready' stored, the final checkpoint not yet written
``delete_renamed``  delete: the session folder renamed aside, not yet removed
``restore_replay``  restore: after each frame replayed from the log
``set_meta``        a session's description about to be written
==================  ====================================================================================

Write errors (in-process, for tests): :func:`fail_writes` makes every store write raise ``OSError(errno)`` (ENOSPC: a
full disk; EROFS: a read-only one) until :func:`heal`. Unset, every hook costs one dict lookup.
"""

from __future__ import annotations

import errno as _errno
import os
import signal
import threading

POINTS = ("before_fsync", "after_fsync", "after_index", "before_send", "checkpoint_files", "checkpoint_rename",
          "finalize_finish", "finalize_stored", "delete_renamed", "restore_replay", "set_meta")

_lock = threading.Lock()
_hits: dict[str, int] = {}
_write_error: int | None = None


def parse(spec: str | None) -> dict[str, int]:
    """``"after_fsync:3,before_send:1"`` -> ``{"after_fsync": 3, "before_send": 1}`` (refuses unknown points)."""
    plan: dict[str, int] = {}
    for item in (spec or "").split(","):
        item = item.strip()
        if not item:
            continue
        name, _, n = item.partition(":")
        if name not in POINTS:
            raise ValueError(f"OMGS_FAULT: unknown point {name!r}; points: {', '.join(POINTS)}")
        try:
            plan[name] = int(n or 1)
        except ValueError:
            raise ValueError(f"OMGS_FAULT: {item!r} must look like NAME:N (N >= 1)") from None
        if plan[name] < 1:
            raise ValueError(f"OMGS_FAULT: {item!r} must look like NAME:N (N >= 1)")
    return plan


_plan = parse(os.environ.get("OMGS_FAULT"))


def point(name: str) -> None:
    """A crash point: SIGKILL this process when ``OMGS_FAULT`` says this is the hit to die on."""
    if not _plan or name not in _plan:
        return
    with _lock:
        _hits[name] = _hits.get(name, 0) + 1
        if _hits[name] == _plan[name]:
            os.kill(os.getpid(), signal.SIGKILL)


def check_write() -> None:
    """Called before every store write: raises the injected write error, if any."""
    code = _write_error
    if code is not None:
        raise OSError(code, f"{os.strerror(code)} (injected)")


def fail_writes(code: int = _errno.ENOSPC) -> None:
    global _write_error
    _write_error = code


def heal() -> None:
    global _write_error
    _write_error = None
