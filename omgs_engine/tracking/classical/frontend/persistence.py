"""The frontend's state as numpy arrays and JSON-able values (no pickle), and back."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from ....camera import Intrinsics
from ..map import KeyframeState, SparseMap


class StatePersistence:
    """Mixin of :class:`ClassicalFrontend`: ``state_dict`` / ``load_state_dict``'s work."""

    def _state_dict(self) -> dict[str, Any]:
        """Numpy arrays and JSON-able values only: tracks, map, keyframes, frame poses, motion model, init buffer.

        Background keyframe work is finished first, and the moved keyframes it reports are kept for the next answer."""
        self._sync()
        for k in self.kf_order:
            self._resolve_pointmap(self.kfs[k])
        s: dict[str, Any] = {
            "meta": json.dumps({"initialized": self.initialized, "n_frames": self.n_frames,
                                "init_frames": self.init_frames, "next_track": self.next_track,
                                "ref_buffer_pos": self.ref_buffer_pos, "kf_order": self.kf_order,
                                "last_kf_index": self.last_kf_index, "lost": self.lost,
                                "ref_kf_tracked": self.ref_kf_tracked, "lost_since": self.lost_since,
                                "refined": self.refined, "prev_ts": self.prev_ts, "prev2_ts": self.prev2_ts,
                                "intrinsics": self.source_intrinsics.to_dict(),
                                "focal_prior": self.focal_prior, "focal_refined": self.focal_refined,
                                "principal_prior": self.principal_prior,
                                "K": self.K.tolist()}),
            "trk_uv": self.trk_uv, "trk_id": self.trk_id, "trk_mp": self.trk_mp,
            "trk_first_kf": np.array([[t, k, u, v] for t, (k, u, v) in self.trk_first_kf.items()],
                                     np.float64).reshape(-1, 4),
            "prev_gray": self.prev_gray if self.prev_gray is not None else np.zeros((0, 0), np.uint8),
            "prev_ids": self.prev_ids if self.prev_ids is not None else np.zeros(0, np.int64),
            "prev_uv": self.prev_uv if self.prev_uv is not None else np.zeros((0, 2), np.float32),
            "prev2_ids": self.prev2_ids if self.prev2_ids is not None else np.zeros(0, np.int64),
            "prev2_uv": self.prev2_uv if self.prev2_uv is not None else np.zeros((0, 2), np.float32),
            "init_candidate": np.concatenate([[self.init_candidate[0]], self.init_candidate[1].ravel()])
            if self.init_candidate is not None else np.zeros(0),
            "last_T_wc": self.last_T_wc if self.last_T_wc is not None else np.zeros((0, 4)),
            "prev_T_wc": self.prev_T_wc if self.prev_T_wc is not None else np.zeros((0, 4)),
        }
        for k, v in self.map.to_arrays().items():
            s[f"map.{k}"] = v
        for k in self.kf_order:
            kf = self.kfs[k]
            for name in ("image", "gray", "T_wc", "points", "confidence", "orb_uv", "orb_desc", "orb_point"):
                s[f"kf.{k}.{name}"] = getattr(kf, name)
            s[f"kf.{k}.meta"] = json.dumps({"frame_index": kf.frame_index, "timestamp": kf.timestamp, "rho": kf.rho,
                                               "rho_pointmap": kf.rho_pointmap,
                                               "median_depth": kf.median_depth})
        idx = sorted(self.frames)
        s["frames.index"] = np.array(idx, np.int64)
        s["frames.timestamp"] = np.array([self.frames[i]["timestamp"] for i in idx], np.float64)
        s["frames.kf"] = np.array([self.frames[i]["kf"] for i in idx], np.int64)
        s["frames.T_rel"] = np.array([self.frames[i]["T_rel"] for i in idx], np.float64).reshape(-1, 4, 4)
        s["frames.rho"] = np.array([self.frames[i]["rho"] for i in idx], np.float64)
        s["frames.source"] = json.dumps([self.frames[i]["source"] for i in idx])
        obs_idx = sorted(self.frame_obs)
        s["frame_obs.index"] = np.array(obs_idx, np.int64)
        s["frame_obs.count"] = np.array([len(self.frame_obs[i][0]) for i in obs_idx], np.int64)
        s["frame_obs.mp"] = np.concatenate([self.frame_obs[i][0] for i in obs_idx] or [np.zeros(0, np.int64)])
        s["frame_obs.uv"] = np.concatenate([self.frame_obs[i][1] for i in obs_idx] or [np.zeros((0, 2), np.float32)])
        moved = sorted(self._pending_moved)  # adjustments not yet handed out: the next answer after a restore has them
        s["pending_moved.ids"] = np.array(moved, np.int64)
        s["pending_moved.T"] = np.array([self._pending_moved[k] for k in moved], np.float64).reshape(-1, 4, 4)
        s["buffer.meta"] = json.dumps([{"index": b["index"], "timestamp": b["timestamp"]} for b in self.buffer])
        for j, b in enumerate(self.buffer):
            for name in ("image", "gray", "ids", "uv"):
                s[f"buffer.{j}.{name}"] = b[name]
        return s

    def _load_state_dict(self, state: dict[str, Any]) -> None:
        meta = json.loads(state["meta"])
        if Intrinsics.from_dict(meta["intrinsics"]) != self.source_intrinsics:
            raise ValueError("state was saved by a frontend with different intrinsics")
        self._sync()  # a background job still running belongs to the state being replaced
        self._reset()
        self.initialized, self.n_frames, self.init_frames = meta["initialized"], meta["n_frames"], meta["init_frames"]
        self.next_track, self.ref_buffer_pos = meta["next_track"], meta["ref_buffer_pos"]
        self.kf_order, self.last_kf_index = [int(k) for k in meta["kf_order"]], meta["last_kf_index"]
        self.lost, self.ref_kf_tracked = meta["lost"], meta["ref_kf_tracked"]
        self.lost_since = int(meta["lost_since"])
        ic = np.asarray(state["init_candidate"], np.float64)
        self.init_candidate = (int(ic[0]), ic[1:].reshape(4, 4)) if ic.size else None
        self.trk_uv = np.asarray(state["trk_uv"], np.float32)
        self.trk_id = np.asarray(state["trk_id"], np.int64)
        self.trk_mp = np.asarray(state["trk_mp"], np.int64)
        self.trk_first_kf = {int(t): (int(k), float(u), float(v)) for t, k, u, v in state["trk_first_kf"]}
        pg = np.asarray(state["prev_gray"])
        self.prev_gray = pg if pg.size else None
        if pg.size:
            self.prev_ids = np.asarray(state["prev_ids"], np.int64)
            self.prev_uv = np.asarray(state["prev_uv"], np.float32)
        self.prev_pyr = self.klt.pyramid(pg) if pg.size else None
        self.prev_ts, self.prev2_ts = meta.get("prev_ts"), meta.get("prev2_ts")
        if self.prev2_ts is not None and "prev2_ids" in state:
            self.prev2_ids = np.asarray(state["prev2_ids"], np.int64)
            self.prev2_uv = np.asarray(state["prev2_uv"], np.float32)
        lt, pt = np.asarray(state["last_T_wc"]), np.asarray(state["prev_T_wc"])
        self.last_T_wc = lt.copy() if lt.size else None
        self.prev_T_wc = pt.copy() if pt.size else None
        self.map = SparseMap.from_arrays({k[4:]: v for k, v in state.items() if k.startswith("map.")})
        for k in self.kf_order:
            km = json.loads(state[f"kf.{k}.meta"])
            kf = KeyframeState(k, int(km["frame_index"]), float(km["timestamp"]), np.asarray(state[f"kf.{k}.image"]),
                               np.asarray(state[f"kf.{k}.gray"]), np.asarray(state[f"kf.{k}.T_wc"], np.float64),
                               float(km["rho"]), float(km["rho_pointmap"]), float(km.get("median_depth", 1.0)))
            for name in ("points", "confidence", "orb_uv", "orb_desc", "orb_point"):
                setattr(kf, name, np.asarray(state[f"kf.{k}.{name}"]))
            self.kfs[k] = kf
        sources = json.loads(state["frames.source"])
        for j, i in enumerate(state["frames.index"]):
            self.frames[int(i)] = {"timestamp": float(state["frames.timestamp"][j]), "kf": int(state["frames.kf"][j]),
                                   "T_rel": np.asarray(state["frames.T_rel"][j], np.float64),
                                   "rho": float(state["frames.rho"][j]), "source": sources[j]}
        self.refined = bool(meta.get("refined", False))
        fp = meta.get("focal_prior")
        self.focal_prior = None if fp is None else (float(fp[0]), float(fp[1]))
        pp = meta.get("principal_prior")
        self.principal_prior = None if pp is None else (float(pp[0]), float(pp[1]), float(pp[2]))
        self.intrinsics = self.source_intrinsics.undistorted()
        self.K = self.intrinsics.K
        refined = meta.get("focal_refined")
        self.focal_refined = None if refined is None else dict(refined)
        if refined is not None:  # the camera as the adjustments left it
            self._use_camera(np.array(meta["K"], np.float64))
        if "frame_obs.index" in state:
            ends = np.cumsum(state["frame_obs.count"])
            for i, a, b in zip(state["frame_obs.index"], ends - state["frame_obs.count"], ends):
                self.frame_obs[int(i)] = (np.asarray(state["frame_obs.mp"][a:b], np.int64),
                                          np.asarray(state["frame_obs.uv"][a:b], np.float32))
        if "pending_moved.ids" in state:
            self._pending_moved = {int(k): np.asarray(T, np.float64)
                                   for k, T in zip(state["pending_moved.ids"], state["pending_moved.T"])}
        for j, b in enumerate(json.loads(state["buffer.meta"])):
            self.buffer.append({"index": b["index"], "timestamp": b["timestamp"],
                                **{n: np.asarray(state[f"buffer.{j}.{n}"]) for n in ("image", "gray", "ids", "uv")}})


__all__ = ["StatePersistence"]
