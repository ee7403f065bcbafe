"""The session's use of device poses and provisional poses: what each frame is answered with.

Per frame, after the frontend tracked it (:meth:`PoseAnswerer.answer`):

1. the device pose (when the frame carries one and ``system.device_prior.enabled``) is checked against the previous
   accepted one (a wild jump is rejected, with the reason); the server has already rejected a non-rigid or
   non-finite one and down-weighted one the device itself calls limited;
2. a frame with both a frontend pose and an accepted device pose joins the online Sim(3)
   (:class:`~omgs_engine.tracking.prior.DeviceAlignment`);
3. the answer: once a device pose was accepted the session's world is the device's (metric, gravity-aligned):
   the frontend's pose mapped by the alignment when it is established, else the device pose itself (before the
   frontend initialises, while it is lost, or while the alignment still lacks evidence). Without device poses the
   frontend's world stays, and while it initialises the frame gets its provisional rotation-only pose.

Each answer says where its pose came from (``pose_source``: ``tracked``, ``device``, ``rotation_only``,
``motion_model``) and whether it is ``provisional``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from ..camera import Intrinsics
from ..config import DevicePriorConfig
from ..frame import Frame
from ..tracking.base import TrackResult, TrackStatus
from ..tracking.prior import DeviceAlignment, check_device_motion


class PoseAnswerer:
    """Device priors and provisional poses of one session (held by :class:`~omgs_engine.system.SlamSystem`)."""

    def __init__(self, cfg: DevicePriorConfig, provisional: bool = True):
        self.cfg, self.provisional = cfg, provisional
        self.alignment = DeviceAlignment.from_config(cfg)
        self.device_world = False  # answers are in the device's world (once a device pose was accepted)
        self.last_device: tuple[float, np.ndarray] | None = None  # (timestamp, raw T_wc) of the last accepted
        self.carrying = False  # the frontend is lost and the device pose carries the session
        self.counts = {"device_used": 0, "device_down_weighted": 0, "device_rejected": 0, "device_carried": 0,
                       "provisional": 0}
        self.last_reason: str | None = None
        # the gravity the device reports in its world: the sum of the accepted unit vectors, their count, and the
        # frames whose gravity disagreed with it (status()["gravity"]: the session's "down" and "up")
        self.gravity_sum = np.zeros(3)
        self.gravity_frames = 0
        self.gravity_ignored = 0

    def state_dict(self) -> dict[str, Any]:
        return {"alignment": self.alignment.state_dict(), "device_world": self.device_world,
                "last_device": None if self.last_device is None else [float(self.last_device[0]),
                                                                      np.asarray(self.last_device[1])],
                "carrying": self.carrying, "counts": dict(self.counts), "last_reason": self.last_reason,
                "gravity": [self.gravity_sum.tolist(), self.gravity_frames, self.gravity_ignored]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.alignment.load_state_dict(state["alignment"])
        self.device_world = bool(state["device_world"])
        last = state["last_device"]
        self.last_device = None if last is None else (float(last[0]), np.asarray(last[1]))
        self.carrying = bool(state["carrying"])
        self.counts.update(state["counts"])
        self.last_reason = state["last_reason"]
        g_sum, n, ignored = state.get("gravity", [[0.0, 0.0, 0.0], 0, 0])
        self.gravity_sum, self.gravity_frames, self.gravity_ignored = np.asarray(g_sum, np.float64), int(n), int(ignored)

    def _gravity(self, g: np.ndarray | None) -> str | None:
        """An accepted device pose's gravity joins the session's (unit vectors averaged) -> why it was ignored, if
        it was: a device's world keeps its gravity, so one far from the session's is a bad reading."""
        if g is None:
            return None
        g = np.asarray(g, np.float64) / np.linalg.norm(g)
        if self.gravity_frames:
            angle = float(np.degrees(np.arccos(np.clip(g @ self._down(), -1.0, 1.0))))
            if angle > self.cfg.max_gravity_change_deg:
                self.gravity_ignored += 1
                return f"gravity ignored: {angle:.1f} degrees from the session's (limit " \
                       f"{self.cfg.max_gravity_change_deg:g})"
        self.gravity_sum += g
        self.gravity_frames += 1
        return None

    def _down(self) -> np.ndarray:
        """The session's gravity direction: the mean of the accepted unit vectors, normalised."""
        return self.gravity_sum / np.linalg.norm(self.gravity_sum)

    # ------------------------------------------------------------------------------------------------ per frame

    def screen(self, f: Frame) -> tuple[Frame, dict[str, Any]]:
        """Before tracking: the frame as the frontend should see it (a rejected device pose removed) and the
        verdict on its device pose (``{"device_pose": used|down_weighted|rejected|ignored, "device_pose_reason"}``,
        empty without one)."""
        d = f.device
        if d is None:
            return f, {}
        if not self.cfg.enabled:
            return replace(f, device=None), {"device_pose": "ignored",
                                              "device_pose_reason": "device priors are disabled in this session's "
                                                                    "config (system.device_prior.enabled=false)"}
        reason = d.reason if d.weight <= 0 else None
        if reason is None and self.last_device is not None:
            reason = check_device_motion(self.last_device[1], f.timestamp - self.last_device[0], d.T_wc,
                                         self.cfg.max_speed_mps, self.cfg.max_turn_dps)
        if d.weight <= 0 or reason is not None:
            self.counts["device_rejected"] += 1
            self.last_reason = reason or "rejected"
            return replace(f, device=None), {"device_pose": "rejected", "device_pose_reason": self.last_reason}
        self.last_device = (float(f.timestamp), np.asarray(d.T_wc, np.float64))
        g_reason = self._gravity(d.gravity)
        extra = {"gravity_reason": g_reason} if g_reason else {}
        if d.weight < 1.0:
            self.counts["device_down_weighted"] += 1
            self.last_reason = d.reason
            return f, {"device_pose": "down_weighted", "device_pose_reason": d.reason, **extra}
        self.counts["device_used"] += 1
        return f, {"device_pose": "used", **extra}

    def answer(self, f: Frame, result: TrackResult, verdict: dict[str, Any],
               estimates: dict[int, np.ndarray] | None = None) -> TrackResult:
        """After tracking: the result as answered (pose in the session's world, with its source and flags in
        ``info``). ``estimates``: refreshed frontend poses of earlier frames (after bundle adjustment), if any."""
        info = dict(result.info)
        info.update(verdict)
        d = f.device
        al = self.alignment
        if estimates:
            al.update_estimates(estimates)
        if d is not None:
            self.device_world = True
            if result.T_wc is not None and result.status != TrackStatus.LOST:
                jump = al.add_pair(f.index, result.T_wc, d.T_wc, d.weight)
                if jump is not None:
                    info["device_jump"] = jump
            else:
                al.add_device_only(f.index, d.T_wc, d.weight)
        T_out, source, provisional = result.T_wc, "tracked", False
        self.carrying = False
        if self.device_world:
            fit = al.fit_result
            lost = result.status == TrackStatus.LOST
            if d is not None and (result.T_wc is None or lost or not al.aligned):
                T_out, source = al.corrected(d.T_wc), "device"
                if lost:
                    self.carrying = True
                    self.counts["device_carried"] += 1
            elif result.T_wc is not None and fit is not None:
                T_out = al.to_device(result.T_wc)
                source = "motion_model" if lost else "tracked"
            elif result.T_wc is not None:  # no device pose yet usable for this frame, no fit: the frontend's own
                source = "motion_model" if lost else "tracked"
        elif result.T_wc is None:
            R = info.pop("provisional_R_wc", None)
            if self.provisional and R is not None:
                T_out = np.eye(4)
                T_out[:3, :3] = R
                source, provisional = "rotation_only", True
                self.counts["provisional"] += 1
        elif result.status == TrackStatus.LOST:
            source = "motion_model"
        info.pop("provisional_R_wc", None)
        info["pose_source"] = source if T_out is not None else None
        info["provisional"] = provisional
        info["world"] = "device" if self.device_world else "frontend"
        return replace(result, T_wc=None if T_out is None else np.asarray(T_out, np.float64), info=info)

    # ------------------------------------------------------------------------------------------------ readers

    def to_world(self, T_est: np.ndarray) -> np.ndarray:
        """A frontend pose -> the session's world (identity until device poses are aligned)."""
        if self.device_world and self.alignment.fit_result is not None:
            return self.alignment.to_device(T_est)
        return T_est

    def world_trajectory(self, traj: list[tuple[int, float, np.ndarray]]) -> list[tuple[int, float, np.ndarray]]:
        """The frontend's trajectory in the session's world: with device poses each frame by the alignment fitted
        on the device poses around it (the device's drift followed along the whole trajectory)."""
        if not self.device_world or self.alignment.fit_result is None:
            return traj
        world = self.alignment.world_poses({i: T for i, _, T in traj})
        return [(i, t, world[i] if i in world else self.to_world(T)) for i, t, T in traj]

    def depth_scale(self) -> float:
        """Map depths (frontend units) -> the session's world (metres once device poses are aligned)."""
        fit = self.alignment.fit_result
        return float(fit.s) if self.device_world and fit is not None else 1.0

    def from_world(self, T_wc: np.ndarray) -> np.ndarray:
        """A pose in the session's world (as a client sends it to render) -> the frontend's world."""
        fit = self.alignment.fit_result
        if self.device_world and fit is not None:
            T = np.array(T_wc, np.float64)
            T[:3, 3] -= self.alignment.correction
            return fit.inverse_apply(T)
        return T_wc

    def status(self) -> dict[str, Any] | None:
        if not self.device_world and not any(self.counts.values()):
            return None
        out: dict[str, Any] = {"world": "device" if self.device_world else "frontend", "carrying": self.carrying,
                               **self.counts, "last_reason": self.last_reason}
        if self.device_world:
            out["alignment"] = self.alignment.status()
        if self.gravity_frames:
            down = self._down()
            out["gravity"] = {"down": down.tolist(), "up": (-down).tolist(), "frames": self.gravity_frames,
                              "ignored": self.gravity_ignored}
        return out


class FocalBuffer:
    """Intrinsics optional: the first ``frames`` frames are held back, the focal length is estimated on them
    (:func:`~omgs_engine.tracking.focal.estimate_focal`), and they are then tracked with the estimate (fx = fy, the
    principal point at the centre), as is every later frame. An estimate less certain than ``max_rel_std`` is not
    used: the frames' own intrinsics stay, and the status says it was a fallback."""

    def __init__(self, frames: int, max_rel_std: float):
        self.frames, self.max_rel_std = frames, max_rel_std
        self.buffer: list[Frame] = []
        self.K: Intrinsics | None = None
        self.info: dict[str, Any] = {"estimated": False, "state": "collecting"}

    @property
    def done(self) -> bool:
        return self.K is not None

    def add(self, f: Frame) -> list[Frame]:
        """-> the frames to track now (none while collecting; the buffer with the estimate once it is made)."""
        if self.done:
            return [replace(f, intrinsics=self.K)]
        self.buffer.append(f)
        if len(self.buffer) < self.frames:
            return []
        from ..tracking.focal import estimate_focal

        K = f.intrinsics
        est = estimate_focal([b.image for b in self.buffer])
        if est is not None and est.std <= self.max_rel_std * est.f:
            self.K = replace(K, fx=est.f, fy=est.f, cx=(K.width - 1) / 2.0, cy=(K.height - 1) / 2.0)
            self.info = {"estimated": True, "state": "estimated", **est.to_dict(), "given_fx": K.fx,
                         "frames": len(self.buffer)}
        else:
            self.K = K
            why = "too little camera motion in the first frames" if est is None else \
                f"too uncertain (relative standard error {est.std / est.f:.3f} > {self.max_rel_std})"
            self.info = {"estimated": False, "state": "fallback", "reason": f"focal length not estimated: {why}; "
                         "the given intrinsics are used", "given_fx": K.fx,
                         **({} if est is None else {"rejected_estimate": est.to_dict()})}
        out = [replace(b, intrinsics=self.K) for b in self.buffer]
        self.buffer = []
        return out


__all__ = ["FocalBuffer", "PoseAnswerer"]
