"""Prometheus metrics (one registry per app): frames answered, pose latency, sessions, Gaussians, queue depths."""

from __future__ import annotations

from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

if TYPE_CHECKING:
    from .manager import SessionManager
    from .session import Answer

LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class _SessionCollector:
    """Per-session gauges read from the sessions at scrape time."""

    def __init__(self, manager: SessionManager):
        self.manager = manager

    def collect(self):
        sessions = GaugeMetricFamily("omgs_sessions", "sessions held by the server", labels=["state"])
        gaussians = GaugeMetricFamily("omgs_gaussians", "Gaussians in each session's map", labels=["session"])
        keyframes = GaugeMetricFamily("omgs_keyframes", "keyframes in each session", labels=["session"])
        queues = GaugeMetricFamily("omgs_queue_depth", "engine worker queue depth", labels=["session", "queue"])
        degraded = GaugeMetricFamily("omgs_storage_degraded", "sessions whose storage refuses writes now (their "
                                     "frames get storage_error answers)")
        failed = CounterMetricFamily("omgs_storage_errors", "store writes that failed (disk full, read-only, I/O)")
        waits = CounterMetricFamily("omgs_upload_waits", "upload frames that waited for live frames (live frames "
                                    "first, OMGS_LIVE_FIRST_WAIT_S)")
        wait_s = CounterMetricFamily("omgs_upload_wait_seconds", "time upload frames waited for live frames")
        by_state: dict[str, int] = {}
        n_degraded = n_failed = 0
        for s in self.manager.all():
            by_state[s.state] = by_state.get(s.state, 0) + 1
            n_degraded += s.storage_error is not None
            n_failed += s.storage_failures
            st = s.engine_status()
            short = s.id[:8]
            gaussians.add_metric([short], float(st.get("gaussians", 0)))
            keyframes.add_metric([short], float(st.get("keyframes", 0)))
            for q, n in st.get("queue_depths", {}).items():
                queues.add_metric([short, q], float(n))
        for state in ("restoring", "active", "finalizing", "ready", "failed"):
            sessions.add_metric([state], float(by_state.get(state, 0)))
        degraded.add_metric([], float(n_degraded))
        failed.add_metric([], float(n_failed))
        waits.add_metric([], float(self.manager.live_first.upload_waits))
        wait_s.add_metric([], float(self.manager.live_first.upload_wait_s))
        yield sessions
        yield degraded
        yield failed
        yield waits
        yield wait_s
        yield gaussians
        yield keyframes
        yield queues


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        self.frames = Counter("omgs_frames", "frame answers sent, by kind (pose, skipped, error, resent)",
                              ["kind"], registry=self.registry)
        self.latency = Histogram("omgs_pose_latency_seconds", "frame received -> pose answer sent",
                                 buckets=LATENCY_BUCKETS, registry=self.registry)
        self.push = Histogram("omgs_engine_push_seconds", "time inside SlamSystem.push per tracked frame (the rest "
                              "of the pose latency is the server: queueing, decoding, storage, sending)",
                              buckets=LATENCY_BUCKETS, registry=self.registry)
        self.streams = Gauge("omgs_streams", "connected WebSocket streams", registry=self.registry)
        self.slow_clients = Counter("omgs_slow_client_closes", "streams closed 4429: the client did not read its "
                                    "answers (outbox over OMGS_MAX_OUTBOX or a send blocked OMGS_SEND_TIMEOUT s)",
                                    registry=self.registry)
        self.limited = Counter("omgs_key_limit_refusals", "requests and frames refused by a per-key limit",
                               ["limit"], registry=self.registry)

    def watch(self, manager: SessionManager) -> None:
        self.registry.register(_SessionCollector(manager))

    def answer(self, ans: Answer) -> None:
        import time

        self.frames.labels(ans.kind).inc()
        if ans.kind == "pose" and ans.received is not None:
            self.latency.observe(time.monotonic() - ans.received)
            if ans.push_seconds is not None:
                self.push.observe(ans.push_seconds)
