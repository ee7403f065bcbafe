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


class _KeyframeEveryFrame:
    """A frontend that makes every frame a keyframe (ground-truth pose and depth) and moves the previous keyframe on
    every call, as bundle adjustment does: the load that makes the mapping queue grow fastest."""

    def __init__(self, seq):
        from omgs_engine.bench.mapping import depth_to_points

        self.seq, self._to_points = seq, depth_to_points
        self._kfs: list = []
        self._traj: list = []

    def track(self, f):
        from omgs_engine.tracking.base import Keyframe, TrackResult, TrackStatus

        r = f.index
        T = np.asarray(self.seq.poses[r], np.float64)
        depth = self.seq.view(r).depth.astype(np.float32)
        kf = Keyframe(len(self._kfs), f.index, float(f.timestamp), f.image, f.intrinsics, T,
                      self._to_points(depth, f.intrinsics), (depth > 0).astype(np.float32))
        moved = {} if not self._kfs else {self._kfs[-1].id: self._kfs[-1].T_wc.copy()}
        self._kfs.append(kf)
        self._traj.append((f.index, float(f.timestamp), T))
        return TrackResult(f.index, float(f.timestamp), T, TrackStatus.TRACKING, new_keyframe=kf,
                           moved_keyframes=moved)

    def trajectory(self):
        return list(self._traj)

    def keyframes(self):
        return list(self._kfs)


def test_keyframe_queue_is_bounded_while_insertion_is_slow_and_no_keyframe_is_lost(seq):
    """Insertion slower than tracking: a frame that makes a keyframe waits while ``keyframe_queue`` keyframes wait
    (the queue never holds more), consecutive pose moves merge into one job, and every keyframe reaches the map."""
    bound = 3
    system = SlamSystem(_cfg(system={"keyframe_queue": bound, "keyframe_queue_wait_s": 10.0}))
    held = threading.Event()
    try:
        system._frontend = _KeyframeEveryFrame(seq)
        add = system._mapper.add_keyframe

        def slow_add(kf, *a, **k):
            held.wait(timeout=10)  # the first insertion blocks until the test lets it go, later ones are slow
            time.sleep(0.05)
            return add(kf, *a, **k)

        system._mapper.add_keyframe = slow_add
        depths = []
        frames = list(seq)[:20]

        def pusher():
            for f in frames:
                system.push(f)
                with system._cv:
                    depths.append((system._queued_keyframes(),
                                   sum(1 for j in system._map_jobs if j.kind == "pose")))

        t = threading.Thread(target=pusher)
        t.start()
        time.sleep(1.0)  # the insertion thread took the first keyframe and sits in it: the queue fills up to the bound
        with system._cv:
            assert system._queued_keyframes() == bound and t.is_alive()  # the pusher waits for room
        held.set()
        t.join(timeout=60)
        assert not t.is_alive()
        assert max(k for k, _ in depths) <= bound
        assert max(p for _, p in depths) <= bound + 1  # a merged pose job between keyframes at most
        system.finish(iterations=0)
        st = system.status()
        assert st["worker_errors"] == []
        bp = st["backpressure"]
        assert bp["keyframe_waits"] > 0 and bp["keyframe_wait_max_s"] >= 0.5 and bp["keyframe_overflows"] == 0
        assert st["keyframes"] == len(frames)
        assert st["map_lag"]["keyframes_inserted"] == len(frames)
        assert set(system._mapper.views) >= set(range(len(frames)))
        assert st["queue_depths"]["mapping"] == 0
    finally:
        held.set()
        system.close()


def test_keyframe_queue_wait_is_bounded_and_the_keyframe_kept():
    """A stuck insertion thread does not stall tracking for longer than ``keyframe_queue_wait_s`` per frame; the
    keyframe is queued anyway and counted. Consecutive pose moves coalesce into one job, the later pose winning."""
    from omgs_engine.system.workers import _MapJob

    system = SlamSystem(_cfg(system={"keyframe_queue": 1, "keyframe_queue_wait_s": 0.3}))
    try:
        with system._cv:
            system._stop = True  # park the workers so nothing takes the queue
            system._cv.notify_all()
        for th in system._threads:
            th.join(timeout=10)
        system._stop = False
        T1, T2, T3 = (np.eye(4) * k for k in (1.0, 2.0, 3.0))
        with system._cv:
            system._queue_pose_job({0: T1, 1: T1})
            system._queue_pose_job({1: T2})
            system._queue_pose_job({2: T3})
        assert len(system._map_jobs) == 1 and system.backpressure["pose_jobs_coalesced"] == 2
        moved = system._map_jobs[0].moved
        assert set(moved) == {0, 1, 2} and moved[1] is T2 and moved[0] is T1
        system._map_jobs.append(_MapJob("keyframe"))
        t0 = time.monotonic()
        with system._cv:
            system._wait_for_keyframe_room()
        waited = time.monotonic() - t0
        assert 0.25 <= waited < 2.0
        assert system.backpressure["keyframe_waits"] == 1 and system.backpressure["keyframe_overflows"] == 1
        system._map_jobs.clear()
    finally:
        system._threads = []
        system.close()


def test_noise_frames_are_answered_and_the_session_goes_on(seq):
    """Frames of random noise before and after initialisation (the same one repeated: frozen noise) made tracking
    raise cv2.error out of push (an internal error in the server); they are answered (initialising, then lost) and
    the sequence after them is tracked."""
    K = seq.intrinsics
    rng = np.random.default_rng(0)
    still = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
    frames = list(seq)
    tracking_only = {"system": {"synchronous": True}, "semantics": {"enabled": False},
                     "mapping": {"iterations_per_keyframe": 0}}  # the map is not the point here
    with SlamSystem(_cfg(**tracking_only)) as system:
        idx = 0

        def push(image):
            nonlocal idx
            r = system.push(Frame(idx, idx / 30.0, image, K))
            idx += 1
            return r

        before = [push(still) for _ in range(10)]
        assert all(r.T_wc is None or r.info.get("provisional") for r in before)
        first = [push(f.image) for f in frames[:18]]
        assert first[-1].status.value == "tracking"
        after = [push(still) for _ in range(5)] + [push(rng.integers(0, 256, still.shape, np.uint8)) for _ in range(5)]
        assert all(r.status.value == "lost" for r in after)
        back = [push(f.image) for f in frames[18:]]
        assert back[-1].status.value in ("tracking", "relocalized")
        st = system.status()
        assert st["frames_received"] == idx and st["frames_rejected"] == 0 and st["worker_errors"] == []
        system.finish(iterations=0)
        assert system.status()["state"] == "ready" and len(system.trajectory()) >= len(frames)


def test_an_opencv_failure_in_tracking_refuses_the_frame(seq, monkeypatch):
    """An OpenCV failure no frontend catches is a frame that cannot be tracked: ValueError (the server's
    frame_rejected), counted, and the next frames are tracked."""
    import cv2

    frames = list(seq)[:16]
    with SlamSystem(_cfg(system={"synchronous": True}, semantics={"enabled": False},
                         mapping={"iterations_per_keyframe": 0})) as system:
        for f in frames[:10]:
            system.push(f)
        real = system._frontend.track

        def boom(frame):
            raise cv2.error("OpenCV(5.1.0) mathfuncs.cpp:1601: error: (-215:Assertion failed) in function 'solvePoly'")

        monkeypatch.setattr(system._frontend, "track", boom)
        with pytest.raises(ValueError, match=r"frame 10 could not be tracked \(OpenCV: .*solvePoly"):
            system.push(frames[10])
        monkeypatch.setattr(system._frontend, "track", real)
        results = [system.push(f) for f in frames[11:]]
        assert results[-1].T_wc is not None and results[-1].status.value != "lost"
        st = system.status()
        assert st["frames_rejected"] == 1 and st["frames_received"] == len(frames)
