"""Live mode's tracking side, deterministic: TUM fr1/rpy at 320x240 with the frames a live run skipped dropped, the
frames as the server gets them (undistorted on the client, JPEG q90), ``wait_for_ba`` off as in live mode, and the
background bundle adjustment arriving a fixed number of frames after its keyframe (``scripts/live_tum.py``'s
emulation). Before the keyframe chosen while an adjustment was pending was re-posed on the adjusted map, this lost
16 frames (86-117); a live run lost 18."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from omgs_engine.config import load_config
from omgs_engine.tracking import make_frontend

ROOT = Path(__file__).resolve().parents[3]
# the seqs a live run at 30 fps on a loaded machine answered `skipped` (98 of 200), recorded by scripts/live_tum.py
SKIP_PATTERN = ROOT / "benchmarks" / "results" / "live_tum_before.json"


def _live_tum():
    spec = importlib.util.spec_from_file_location("live_tum", ROOT / "scripts" / "live_tum.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("ba_delay", [1, 3])
def test_live_skip_pattern_loses_at_most_two_frames(tum_rpy_path, ba_delay):
    live_tum = _live_tum()
    drop = set(json.loads(SKIP_PATTERN.read_text())["result"]["skipped_seqs"])
    assert len(drop) > 40  # a pattern with many skips, bursts included
    frames = live_tum.jpeg_roundtrip(live_tum.load_frames(str(tum_rpy_path), (320, 240)), 90)
    res = live_tum.emulate(frames, drop, ba_delay, [])
    st = res["status"]
    assert st.get("lost", 0) <= 2, res
    assert sum(st.values()) == len(frames) - len(drop)
    assert st.get("tracking", 0) >= 0.7 * (len(frames) - len(drop))


def test_delayed_adjustment_hook_defers_the_sync(tum_rpy_path):
    """The emulation hook itself: with a delay, the adjustment of a keyframe is still pending on the next frame."""
    live_tum = _live_tum()
    frames = live_tum.load_frames(str(tum_rpy_path), (320, 240))[:60]
    fe = make_frontend(load_config(None, ["tracking.classical.wait_for_ba=false"]), frames[0].intrinsics)
    live_tum.delay_adjustments(fe, 10**6)  # never applied unless a keyframe or a blocking sync asks
    pending_seen = 0
    for f in frames:
        pending_before = fe._pending_ba is not None
        fe.track(f)
        pending_seen += pending_before
    fe.close()
    assert fe.initialized and pending_seen > 0
