"""The load matrix's table (scripts/load_test.py --table, docs/reliability.md) from a recorded JSON."""

from __future__ import annotations

import json

from .conftest import load_script


def _doc() -> dict:
    cfg = {"live_sessions": 1, "upload_sessions": 1, "fps": 30.0, "seconds": 60.0,
           "sessions": [{"mode": m, "sent": 10, "answered": 10, "pose": 9, "skipped": 1, "errors": 0,
                         "pose_latency_ms_p50": 20.0, "pose_latency_ms_p99": 90.0, "seconds": 60.0}
                        for m in ("live", "upload")],
           # the RSS rises while the first pass is mapped, is flat from 30 s to 60 s, then the refinement adds 500
           "rss_mb": [[0.0, 100.0], [20.0, 900.0], [30.0, 1000.0], [45.0, 1010.0], [60.0, 1040.0], [80.0, 1540.0]],
           "rss_mb_max": 1540.0, "rss_mb_second_half_growth": 530.0,
           "queue_depths": [{"t": 1.0, "depths": [], "keyframes": [3, 4], "gaussians": [1, 1]},
                            {"t": 50.0, "depths": [], "keyframes": [15, 14], "gaussians": [1, 1]},
                            {"t": 70.0, "depths": [], "keyframes": [16], "gaussians": [1]}],
           "max_queue_depths": {"mapping": 3, "semantics": 2}}
    return {"date": "2026-12-20T00:00:00+00:00", "commit": "abcdef0123", "configs": [cfg]}


def test_the_table_counts_the_stream_growth_and_the_most_keyframes(tmp_path):
    lt = load_script("load_test")
    doc = _doc()
    assert lt.stream_rss_growth(doc["configs"][0]) == 40.0  # 30 s -> 60 s only
    path = tmp_path / "m.json"
    path.write_text(json.dumps(doc))
    rows = lt.matrix_table([str(path)]).splitlines()
    first = [c.strip() for c in rows[2].split("|")]
    assert first[1:5] == ["2026-12-20 `abcdef0`", "1 + 1", "live", "10"]
    assert first[10:15] == ["1540", "40", "530", "29", "3"]  # peak, stream growth, all-samples growth, 15 + 14, queue
    assert len(rows) == 4 and rows[3].count("|") == rows[0].count("|")
