"""SlamSystem on short synthetic sequences with the CPU default backends (classical frontend, torch splatter,
graph segmenter, no image-text model)."""

from __future__ import annotations

import os
import sys
import threading
import time

import numpy as np
import pytest

from omgs_engine.config import OmgsConfig
from omgs_engine.frame import Frame
from omgs_engine.system import SlamSystem, TextQueryUnavailable

FAST = {
    "mapping": {"map_resolution": 80, "iterations_per_keyframe": 3, "final_iterations": 5},
    "semantics": {"sample_pixels": 256},
    "system": {"track_long_side": None},
}


def _cfg(**extra) -> OmgsConfig:
    cfg = OmgsConfig().merged(FAST)
    return cfg.merged(extra) if extra else cfg


@pytest.fixture(scope="module")
def seq():
    from omgs_engine.datasets.synthetic import render_sequence

    return render_sequence(1, frames=30, width=160, height=120, n_objects=5)


def _run(system: SlamSystem, frames) -> list:
    return [system.push(f) for f in frames]


def test_every_frame_answered_and_readers_work(seq):
    with SlamSystem(_cfg(system={"synchronous": True})) as system:
        results = _run(system, seq)
        assert len(results) == len(seq)
        st = system.status()
        assert st["frames_received"] == len(seq)
        assert st["keyframes"] >= 2 and st["gaussians"] > 0
        assert st["frames_tracked"] == sum(r.T_wc is not None and not r.info.get("provisional") for r in results)
        assert st["backends"]["image_text"].startswith("none")
        assert st["text_queries"]["available"] is False and "image-text" in st["text_queries"]["reason"]
        system.finish()
        assert system.status()["state"] == "ready"
        traj = system.trajectory()
        assert len(traj) >= st["frames_tracked"]
        _, _, T = traj[-1]
        K = seq.intrinsics
        rgb = system.render(T, K, "rgb")
        assert rgb.shape == (K.height, K.width, 3) and rgb.dtype == np.uint8 and rgb.std() > 1
        depth = system.render(T, K, "depth")
        assert depth.shape == (K.height, K.width) and np.isfinite(depth).all() and (depth > 0).mean() > 0.5
        feats = system.render(T, K, "features")
        assert feats.shape == (K.height, K.width, 3) and feats.dtype == np.uint8
        with pytest.raises(TextQueryUnavailable, match="image-text"):
            system.query_text("a chair")
        with pytest.raises(TextQueryUnavailable):
            system.render(T, K, "relevancy", text="a chair")
        q = system.query_point(T, K, K.width // 2, K.height // 2, scale=3)  # coarsest level
        assert q.count > 0 and q.mask is not None and q.mask[K.height // 2, K.width // 2]
        assert np.all(q.bbox_min <= q.centroid) and np.all(q.centroid <= q.bbox_max)


def test_bad_frames_are_rejected_and_the_session_goes_on(seq):
    with SlamSystem(_cfg(system={"synchronous": True})) as system:
        system.push(seq[0])
        small = seq.intrinsics.scaled(80, 60)
        bad = Frame(1, seq[1].timestamp, np.zeros((60, 80, 3), np.uint8), small)
        with pytest.raises(ValueError, match="camera changed"):
            system.push(bad)
        with pytest.raises(ValueError):
            system.render(np.full((4, 4), np.nan), seq.intrinsics)
        for f in list(seq)[1:6]:
            system.push(f)
        st = system.status()
        assert st["frames_rejected"] == 1 and st["frames_received"] == 7


def test_threaded_workers_drain_and_stop(seq):
    system = SlamSystem(_cfg())
    try:
        _run(system, list(seq)[:20])
        assert system.wait_idle(timeout=300)
        st = system.status()
        assert st["queue_depths"] == {"mapping": 0, "semantics": 0}
        assert st["mapping_iterations"] > 0 and st["worker_errors"] == []
        assert "tracking" in st["timings_ms"] and "mapping_iteration" in st["timings_ms"]
    finally:
        system.close()
    assert not any(t.name.startswith("omgs-") for t in threading.enumerate())


def test_worker_failure_is_reported_not_swallowed(seq, monkeypatch):
    system = SlamSystem(_cfg())
    try:
        def boom(*a, **k):
            raise RuntimeError("disk on fire")

        monkeypatch.setattr(system._mapper, "add_keyframe", boom)
        _run(system, list(seq)[:12])
        system.wait_idle(timeout=120)
        st = system.status()
        assert st["state"] == "failed" and "disk on fire" in st["worker_errors"][0]
        with pytest.raises(RuntimeError, match="disk on fire"):
            system.finish()
    finally:
        system.close()


def test_checkpoint_restore_matches_uninterrupted_run(seq, tmp_path):
    frames = list(seq)
    cfg = _cfg(system={"synchronous": True})
    with SlamSystem(cfg) as full:
        _run(full, frames)
        full.finish()
        ref_status, ref_traj = full.status(), full.trajectory()

    with SlamSystem(cfg) as first:
        _run(first, frames[:15])
        first.checkpoint(tmp_path / "ckpt")
    resumed = SlamSystem.restore(tmp_path / "ckpt", device="cpu")
    with resumed:
        assert resumed.status()["frames_received"] == 15
        _run(resumed, frames[15:])
        resumed.finish()
        st, traj = resumed.status(), resumed.trajectory()

    assert st["frames_received"] == ref_status["frames_received"]
    assert st["keyframes"] == ref_status["keyframes"]
    assert abs(st["gaussians"] - ref_status["gaussians"]) <= 0.05 * ref_status["gaussians"]
    assert len(traj) == len(ref_traj)
    pos = np.array([T[:3, 3] for _, _, T in traj])
    ref = np.array([T[:3, 3] for _, _, T in ref_traj])
    extent = np.linalg.norm(ref.max(0) - ref.min(0))
    assert np.abs(pos - ref).max() <= 0.02 * extent


@pytest.mark.skipif(not hasattr(os, "setpriority") or not sys.platform.startswith("linux"),
                    reason="per-thread nice values are a Linux feature")
def test_workers_run_nicer_than_the_process():
    system = SlamSystem(_cfg(system={"worker_nice": 5}))
    try:
        base = os.getpriority(os.PRIO_PROCESS, 0)
        deadline = time.monotonic() + 10
        seen = {}
        while time.monotonic() < deadline and len(seen) < 3:
            for t in threading.enumerate():
                if t.name.startswith("omgs-") and t.native_id is not None:
                    seen[t.name] = os.getpriority(os.PRIO_PROCESS, t.native_id)
            time.sleep(0.05)
        # optimisation and semantics yield to tracking; map insertion keeps the process priority (system.insert_nice)
        assert seen.get("omgs-insert") == base, seen
        workers = {k: v for k, v in seen.items() if k != "omgs-insert"}
        assert len(workers) >= 2 and all(v == min(19, base + 5) for v in workers.values()), seen
    finally:
        system.close()


def test_held_out_frames_never_become_mapping_frames(seq):
    """push(train=False): the frame is tracked but never trained on (omgs run holds its scored views out this way);
    the mapping frame moves to the next frame instead."""
    from omgs_engine.mapping.mapper import mapping_view_id

    with SlamSystem(_cfg(system={"synchronous": True}, mapping={"mapping_frame_every": 1})) as system:
        held = set(range(1, len(seq), 2))
        results = [system.push(f, train=f.index not in held) for f in seq]
        views = set(system._mapper.views)
        keyframes = {v.frame_index for v in system._mapper.views.values() if v.kind == "keyframe"}
    mapping = {v for v in views if v < 0}
    assert mapping, "with mapping_frame_every=1 the trained frames must become mapping frames"
    for i in held - keyframes:
        assert mapping_view_id(i) not in views
    trained = {r.index for r in results if r.T_wc is not None and r.index not in held | keyframes}
    assert {mapping_view_id(i) for i in trained} & mapping
