"""The frontend's working state: tracks, map, keyframes, the motion model, the initialisation buffer, and the
frame poses, stored relative to their reference keyframe with its Sim(3) scale at that time (so bundle adjustment
corrections, a change of local scale included, reach every pose)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..geometry import orthonormalize
from ..map import KeyframeState, SparseMap


class FrontendState:
    """Mixin of :class:`ClassicalFrontend`: the state every other part reads and writes (set up by ``_reset``)."""

    def _reset(self) -> None:
        self._pending_ba = None
        self._pending_moved: dict[int, np.ndarray] = {}
        self.initialized = False
        self.n_frames = 0
        self.init_frames: int | None = None  # frames consumed before the map existed
        self.trk_uv = np.zeros((0, 2), np.float32)
        self.trk_id = np.zeros(0, np.int64)
        self.trk_mp = np.zeros(0, np.int64)
        self.next_track = 0
        self.trk_first_kf: dict[int, tuple[int, float, float]] = {}  # track -> (kf id, u, v) of first keyframe
        self.prev_gray: np.ndarray | None = None
        self.prev_pyr: np.ndarray | None = None
        self.prev_ids: np.ndarray | None = None
        self.prev_uv: np.ndarray | None = None
        # the frame before the previous one (tracks, timestamp) and the previous timestamp: the angular velocity the
        # rolling-shutter correction assumes
        self.prev2_ids: np.ndarray | None = None
        self.prev2_uv: np.ndarray | None = None
        self.prev_ts: float | None = None
        self.prev2_ts: float | None = None
        self.buffer: list[dict[str, Any]] = []  # pre-initialisation frames: index, timestamp, image, ids, uv
        self.ref_buffer_pos = 0
        self.provisional_R_wc = np.eye(3)  # rotation-only pose of the last initialising frame (first frame = I)
        self.init_candidate: tuple[int, np.ndarray] | None = None
        self.lost_since = -1
        self.map = SparseMap()
        self.kfs: dict[int, KeyframeState] = {}
        self.kf_order: list[int] = []
        self.frames: dict[int, dict[str, Any]] = {}  # index -> timestamp, kf, T_rel [4, 4], rho, source
        # index -> (map point ids [n] int64, pixels [n, 2] float32) the frame's pose was solved from (final refinement)
        self.frame_obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.refined = False
        self.refined_frames = 0
        self.last_T_wc: np.ndarray | None = None
        self.prev_T_wc: np.ndarray | None = None
        self.last_kf_index = -1
        self.lost = False
        self.ref_kf_tracked = 0

    def _attach(self, index: int, timestamp: float, kf_id: int, T_rel: np.ndarray, source: str) -> None:
        """Store a frame's pose relative to keyframe ``kf_id`` (T_rel [4, 4]: frame camera -> keyframe camera)."""
        self.frames[int(index)] = {"timestamp": float(timestamp), "kf": int(kf_id), "T_rel": T_rel.copy(),
                                   "rho": float(self.kfs[kf_id].rho), "source": source}

    def _frame_pose(self, index: int) -> np.ndarray:
        f = self.frames[index]
        kf = self.kfs[f["kf"]]
        T_rel = f["T_rel"].copy()
        T_rel[:3, 3] *= kf.rho / f["rho"]  # the keyframe's local Sim(3) scale change since the frame was attached
        return orthonormalize(kf.T_wc @ T_rel)


__all__ = ["FrontendState"]
