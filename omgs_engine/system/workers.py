"""The background workers of a running system: the mapping and the semantic thread and their job queues.

See the package docstring for the queue policy. With ``system.synchronous`` the same jobs run inline after each frame.
"""

from __future__ import annotations

import logging
import time
import traceback
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..camera import Intrinsics
from ..threads import lower_thread_priority
from ..tracking.base import Keyframe

log = logging.getLogger("omgs.system")


@dataclass
class _MapJob:
    kind: Literal["keyframe", "mapping", "pose"]
    keyframe: Keyframe | None = None
    frame_index: int = -1
    image: np.ndarray | None = None
    T_wc: np.ndarray | None = None
    intrinsics: Intrinsics | None = None
    moved: dict[int, np.ndarray] | None = None


class Workers:
    """Queue and worker methods of :class:`~omgs_engine.system.SlamSystem` (mixed into it)."""

    def _queued_mapping_frames(self) -> int:
        return sum(1 for j in self._map_jobs if j.kind != "pose")

    def _queued_keyframes(self) -> int:
        return sum(1 for j in self._map_jobs if j.kind == "keyframe")

    def _queue_pose_job(self, moved: dict[int, np.ndarray]) -> None:
        """Queue keyframe moves (under ``_cv``). Moves right after a queued pose job merge into it, the later pose of a
        keyframe winning: applying the merged job is applying both in order, since a move sets the absolute pose."""
        last = self._map_jobs[-1] if self._map_jobs else None
        if last is not None and last.kind == "pose":
            last.moved.update(moved)
            self.backpressure["pose_jobs_coalesced"] += 1
        else:
            self._map_jobs.append(_MapJob("pose", moved=dict(moved)))

    def _wait_for_keyframe_room(self) -> None:
        """Backpressure (under ``_cv``, in the tracking thread): while ``system.keyframe_queue`` keyframes wait for
        insertion, wait for the insertion thread to take them, at most ``system.keyframe_queue_wait_s``; past that the
        keyframe is queued anyway (never dropped) and counted. No wait when the jobs run inline, the system stops, or
        a worker failed (the queue would not drain)."""
        limit = self.cfg.system.keyframe_queue
        if self.cfg.system.synchronous or self._queued_keyframes() < limit:
            return
        t0 = time.monotonic()
        deadline = t0 + self.cfg.system.keyframe_queue_wait_s
        self.backpressure["keyframe_waits"] += 1
        while self._queued_keyframes() >= limit and not self._stop and not self.worker_errors:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.backpressure["keyframe_overflows"] += 1
                log.warning("keyframe queue still full (%d) after %.1f s: queued past system.keyframe_queue",
                            self._queued_keyframes(), self.cfg.system.keyframe_queue_wait_s)
                break
            self._cv.wait(timeout=min(remaining, 0.2))
        waited = time.monotonic() - t0
        self.backpressure["keyframe_wait_s"] += waited
        self.backpressure["keyframe_wait_max_s"] = max(self.backpressure["keyframe_wait_max_s"], waited)

    def _take(self, which: str) -> list:
        """Block until jobs arrive (or stop); return all pending jobs of a queue and mark the worker busy."""
        q = self._map_jobs if which == "insert" else self._sem_jobs
        with self._cv:
            while not q and not self._stop:
                self._cv.wait(timeout=0.5)
            jobs = list(q)
            q.clear()
            self._busy[which] = bool(jobs)
            if jobs:
                self._cv.notify_all()  # a frame waiting for room in the keyframe queue goes on
            return jobs

    def _done(self, which: str) -> None:
        with self._cv:
            self._busy[which] = False
            self._cv.notify_all()

    def _apply_map_jobs(self, jobs: list[_MapJob]) -> int:
        """Insert keyframes / mapping frames and move keyframes, in order; return how many new views arrived. Each
        job goes in on its own, so a keyframe is in the map as soon as its own pointmap is ready."""
        new_views = 0
        for job in jobs:
            if job.kind == "keyframe":  # a pointmap still being built by the frontend is waited for here, unlocked
                with self.timings.time("pointmap_wait"):
                    _ = job.keyframe.points
            with self._cv:
                self._inserting += 1  # the optimisation thread lets insertion have the map lock first
            try:
                new_views += self._insert_jobs([job])
            finally:
                with self._cv:
                    self._inserting -= 1
                    self._cv.notify_all()
        return new_views

    def _insert_jobs(self, jobs: list[_MapJob]) -> int:
        new_views = 0
        with self._map_lock:
            for job in jobs:
                if job.kind == "pose":
                    for kf_id, T in job.moved.items():
                        self._mapper.update_pose(kf_id, T)
                elif job.kind == "keyframe":
                    with self.timings.time("map_insert"):
                        self._mapper.add_keyframe(job.keyframe)
                    now = time.monotonic()
                    with self._cv:
                        self._kf_inserted[job.keyframe.id] = (now, self._mapper.iteration)
                        made = self._kf_made.get(job.keyframe.id, now)
                        self._insert_latency_max = max(self._insert_latency_max, now - made)
                    new_views += 1
                else:
                    self._mapper.add_mapping_frame(job.frame_index, job.image, job.T_wc, job.intrinsics)
                    with self._cv:
                        self.counters["mapping_frames"] += 1
                    new_views += 1
        return new_views

    def map_lag(self) -> dict[str, Any]:
        """How far the map is behind the frontend: keyframes made / inserted (their Gaussians are in the map) /
        optimised (``iterations_per_keyframe`` mapping iterations since insertion), seconds since the oldest keyframe
        not yet in the map was made (0 when all are in), and the largest insertion delay so far."""
        with self._cv:
            now = time.monotonic()
            waiting = [t for k, t in self._kf_made.items() if k not in self._kf_inserted]
            it, need = self._mapper.iteration, self.cfg.mapping.iterations_per_keyframe
            return {"keyframes_made": len(self._kf_made), "keyframes_inserted": len(self._kf_inserted),
                    "keyframes_optimised": sum(1 for _, i in self._kf_inserted.values() if it - i >= need),
                    "seconds_behind": round(now - min(waiting), 3) if waiting else 0.0,
                    "max_insert_delay_s": round(self._insert_latency_max, 3)}

    def _optimize(self, iterations: int) -> None:
        """Run mapping iterations one at a time so readers can take snapshots in between."""
        for _ in range(iterations):
            with self._cv:  # a lock is not fair: without this the optimiser takes it back at once, iteration after
                while self._inserting and not self._stop:  # iteration, and a keyframe waits for many of them
                    self._cv.wait(timeout=0.05)
            if self._stop:
                return
            if not self.cfg.system.synchronous:  # forward and backward outside the map lock (Mapper.step_unlocked)
                with self.timings.time("mapping_iteration"):
                    made = self._mapper.step_unlocked(self._map_lock)
                with self._cv:
                    if made:
                        self.counters["mapping_iterations"] += 1
                    elif made is False:
                        self.counters["mapping_steps_dropped"] += 1  # the map changed under it
                continue
            with self._map_lock, self.timings.time("mapping_iteration"):
                self._mapper.optimize(1)
            with self._cv:
                self.counters["mapping_iterations"] += 1

    def _run_pending_mapping(self) -> None:
        with self._cv:
            jobs = list(self._map_jobs)
            self._map_jobs.clear()
        if jobs:
            n = self._apply_map_jobs(jobs)
            if n:
                self._optimize(self.cfg.mapping.iterations_per_keyframe)

    def _run_pending_semantics(self) -> None:
        with self._cv:
            kfs = list(self._sem_jobs)
            self._sem_jobs.clear()
        for kf in kfs:
            self._process_semantic_keyframe(kf)

    def _process_semantic_keyframe(self, kf: Keyframe) -> None:
        assert self._semantics is not None
        with self.timings.time("semantics_keyframe"):
            prepared = self._semantics.prepare_keyframe_from(kf)  # segmentation + encoding: heavy, no lock
            with self._map_lock:
                self._semantics.commit_keyframe(prepared)  # memory bank, scale levels: under the lock

    def _worker(self, which: str, body) -> None:
        lower_thread_priority(self.cfg.system.worker_nice)
        while True:
            jobs = self._take(which)
            if not jobs:
                if self._stop:
                    return
                continue
            try:
                body(jobs)
            except Exception as exc:  # noqa: BLE001  reported in status, re-raised by finish(); the worker stops
                self._worker_failed(which, exc)
                return
            finally:
                self._done(which)

    def _worker_failed(self, which: str, exc: Exception) -> None:
        msg = f"{which} worker failed: {type(exc).__name__}: {exc}"
        log.error("%s\n%s", msg, traceback.format_exc())
        with self._cv:
            self.worker_errors.append(msg)
            self._busy[which] = False
            self._cv.notify_all()

    def _insert_loop(self) -> None:
        """The insertion thread (``system.insert_nice``, the process priority by default): keyframes, mapping frames
        and pose moves enter the map as they come, each keyframe as soon as its pointmap is ready; each new view
        gives the optimisation thread ``iterations_per_keyframe`` iterations to run (a backlog shares one budget)."""
        lower_thread_priority(self.cfg.system.insert_nice)
        while True:
            jobs = self._take("insert")
            if not jobs:
                if self._stop:
                    return
                continue
            try:
                n = self._apply_map_jobs(jobs)
                with self._cv:
                    if n:
                        self._to_optimise = self.cfg.mapping.iterations_per_keyframe
            except Exception as exc:  # noqa: BLE001  reported in status, re-raised by finish(); the thread stops
                self._worker_failed("insert", exc)
                return
            finally:
                self._done("insert")

    def _mapping_loop(self) -> None:
        """The optimisation thread (``system.worker_nice``): runs the iterations the insertion thread asked for, one
        at a time (a view inserted meanwhile resets the budget to ``iterations_per_keyframe``)."""
        lower_thread_priority(self.cfg.system.worker_nice)
        while True:
            with self._cv:
                while self._to_optimise <= 0 and not self._stop:
                    self._cv.wait(timeout=0.5)
                if self._stop:
                    return
                self._to_optimise -= 1
                self._busy["mapping"] = True
            try:
                self._optimize(1)
            except Exception as exc:  # noqa: BLE001
                self._worker_failed("mapping", exc)
                return
            finally:
                self._done("mapping")

    def _semantic_loop(self) -> None:
        def body(kfs):
            for kf in kfs:
                self._process_semantic_keyframe(kf)

        self._worker("semantics", body)

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until both queues are empty and no worker is busy (or a worker failed). True when idle."""
        deadline = None if timeout is None else time.monotonic() + timeout
        if self.cfg.system.synchronous:
            self._run_pending_semantics()
            self._run_pending_mapping()
            return True
        with self._cv:
            while (self._map_jobs or self._sem_jobs or self._to_optimise > 0 or any(self._busy.values())) \
                    and not self.worker_errors:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._cv.wait(timeout=0.2 if remaining is None else min(0.2, remaining))
        return not self.worker_errors

    def _raise_worker_errors(self) -> None:
        if self.worker_errors:
            raise RuntimeError("; ".join(self.worker_errors))
