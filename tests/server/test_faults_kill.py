"""Kill -9 at every step that writes (scripts/fault_matrix.py, on the fake engine): a real omgs-server process kills
itself at each crash point, is restarted, and the client's history is checked: every acknowledged frame present and
resent identical, every frame sent again answered exactly once, each frame held once, restored poses equal to the
acknowledged ones. The real engine in synchronous and asynchronous mode runs in the script's full matrix (recorded in
benchmarks/results/fault_matrix.json)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from omgs_server import faults

ROOT = Path(__file__).resolve().parents[2]


def _matrix():
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import fault_matrix
    finally:
        sys.path.pop(0)
    return fault_matrix


def test_every_crash_point_is_in_the_matrix():
    fm = _matrix()
    assert sorted(c[0] for c in fm.CASES) == sorted(faults.POINTS)


def test_fault_spec_is_checked():
    assert faults.parse("after_fsync:3, before_send") == {"after_fsync": 3, "before_send": 1}
    for bad in ("nowhere:1", "after_fsync:0", "after_fsync:x"):
        with pytest.raises(ValueError):
            faults.parse(bad)


def test_kill9_at_every_crash_point_loses_nothing_acknowledged():
    fm = _matrix()
    rec = fm.run_matrix(["fake"], out=None, n_frames=12)
    bad = [c for c in rec["cases"] if not c.get("ok")]
    assert not bad, bad
    t = rec["totals"]
    assert t["cases"] == len(fm.CASES) and t["faults_injected"] == len(fm.CASES) and t["frames_lost"] == 0
    assert t["frames_acknowledged"] > 0
    assert all(c["killed"] for c in rec["cases"])  # each crash point was reached: the process died there


def test_api_keys_stay_out_of_the_server_log(tmp_path):
    """uvicorn logs each WebSocket's path with its query string: a ``?token=KEY`` there is redacted."""
    import httpx
    from websockets.sync.client import connect

    fm = _matrix()
    srv = fm.Server(tmp_path / "data", fake=True).start()
    try:
        sid = httpx.post(srv.url + "/v1/sessions", json={}, headers=srv.headers, timeout=60).json()["session_id"]
        with connect(f"ws://127.0.0.1:{srv.port}/v1/sessions/{sid}/stream?token={fm.KEY}", open_timeout=30) as ws:
            ws.recv(timeout=30)
        httpx.get(srv.url + f"/v1/sessions/{sid}?token={fm.KEY}", timeout=30)
    finally:
        srv.stop()
    log = srv.log()
    assert "WebSocket /v1/sessions/" in log and "token=[redacted]" in log
    assert fm.KEY not in log
