"""The keyframe work off the tracking path (``background_keyframes``): one single-worker pool per kind ("ba" for the
bundle adjustment and the ORB descriptors, "pointmap" for the plane sweep), applying a finished adjustment at the
start of the next call, and the BLAS thread limit. Nothing depends on thread timing: the results equal a
synchronous run's."""

from __future__ import annotations

import contextlib
import heapq
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from ....threads import lower_thread_priority


class BackgroundWork:
    """Mixin of :class:`ClassicalFrontend`: the background keyframe workers."""

    def _blas_limit(self):
        # the matrices here are small: a multi-threaded BLAS only pays its thread start-up (badly on shared cores)
        if self._blas is None:
            return contextlib.nullcontext()
        return self._blas.limit(limits=self.cfg.blas_threads, user_api="blas")

    def _executor(self, kind: str) -> ThreadPoolExecutor:
        """One single-worker pool per kind ("ba", "pointmap"): an adjustment never queues behind a plane sweep, and
        jobs of one kind run in submission order."""
        if kind not in self._pools:
            nice = self._background_nice if kind == "pointmap" else 0
            self._pools[kind] = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"omgs-keyframe-{kind}",
                                                   initializer=lower_thread_priority, initargs=(nice,))
        return self._pools[kind]

    def _sync(self, block: bool = True) -> None:
        """Apply the background bundle adjustment of the last keyframe, waiting for it if it is still running (or,
        with ``block=False``, leaving it for a later call)."""
        if self._pending_ba is None or (not block and not self._pending_ba[1].done()):
            return
        problem, fut, kid = self._pending_ba
        self._pending_ba = None
        res, uv_orb, desc = fut.result()
        moved = self._ba_apply(problem, res) if res is not None else {}
        kf = self.kfs[kid]
        self._settle_keyframe(kf, uv_orb, desc)
        newest = heapq.nlargest(2, self.frames)
        if newest and newest[0] == kf.frame_index:
            self.last_T_wc = kf.T_wc.copy()  # the motion model continues from the adjusted keyframe pose
        elif newest:  # applied some frames later (wait_for_ba=False): they moved with their keyframe
            self.last_T_wc = self._frame_pose(newest[0])
            if len(newest) > 1:
                self.prev_T_wc = self._frame_pose(newest[1])
        moved[kid] = kf.sim3_T_wc()  # handed out with its PnP pose: always report where it went
        self._pending_moved.update(moved)

    def _background_ba(self, problem: dict[str, Any] | None, gray: np.ndarray):
        self._ba_idle.clear()
        try:
            with self._blas_limit():
                res = self._solve_ba(problem) if problem is not None else None
            uv_orb, desc = self._bg_orb.detect(gray)
        finally:
            self._ba_idle.set()
        return res, uv_orb, desc


def blas_controller():
    """A threadpoolctl controller, or None when threadpoolctl is not installed (BLAS threads then stay as they are)."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:
        return None
    return ThreadpoolController()


__all__ = ["BackgroundWork", "blas_controller"]
