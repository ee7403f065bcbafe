"""The paper's tracking frontend (MASt3R-SLAM) behind the omgs Frontend protocol.

Per frame: encode; decode the pair (frame, last keyframe); match the keyframe's points (predicted in the frame's
camera) to the frame's pointmap by iterative projection; Sim(3) Gauss-Newton on ray + distance residuals; fuse the
keyframe's pointmap; a new keyframe when min(match fraction, unique fraction) < 0.333, which the backend connects to
the previous keyframe and to retrieved loop candidates and then optimises globally. Under 5% valid matches the frame
is lost and the next frames try to relocalise against retrieved keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ...camera import Intrinsics, Undistorter
from ...config import Mast3rTrackingConfig
from ...frame import Frame
from ...keyframe import Keyframe
from ..base import TrackResult, TrackStatus
from .backend import Edge, KeyframeGraph, pooled_descriptor, retrieve
from .inference import Mast3rInference, image_tensor, prepare_image, stack_encoded
from .matching import match_pointmaps
from .model import Encoded, PairOutput, load_mast3r
from .tracker import (
    constrain_to_rays,
    fuse_pointmap,
    match_fractions,
    pixel_rays,
    solve_sim3_ray_dist,
    transform_points,
)

__all__ = ["Mast3rFrontend"]

_MOVE_EPS = 1e-6


@dataclass
class _KF:
    """A keyframe's working state. X: [h*w, 3] canonical pointmap (camera frame); C: [h*w] summed confidence."""

    id: int
    frame_index: int
    timestamp: float
    image: np.ndarray
    intrinsics: Intrinsics
    T_wc: np.ndarray
    X: torch.Tensor
    C: torch.Tensor
    n: int = 1
    enc: Encoded | None = None
    gdesc: torch.Tensor | None = None

    def avg_conf(self) -> torch.Tensor:
        return self.C / self.n


class Mast3rFrontend:
    """MASt3R-SLAM tracking: ``track(frame) -> TrackResult`` for each frame, in order."""

    def __init__(self, cfg: Mast3rTrackingConfig, intrinsics: Intrinsics, checkpoint_path: str | Path,
                 device: str | torch.device = "cpu"):
        if torch.device(device).type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested for the MASt3R frontend but CUDA is not available")
        self._setup(cfg, intrinsics, Mast3rInference(load_mast3r(checkpoint_path, device)), device)

    @classmethod
    def from_inference(cls, cfg: Mast3rTrackingConfig, intrinsics: Intrinsics, inference: Mast3rInference,
                       device: str | torch.device = "cpu") -> Mast3rFrontend:
        """A frontend around a ready inference object (a loaded network, or anything with its encode / decode / mono
        API, such as a ground-truth pointmap oracle for evaluating the SLAM machinery alone)."""
        self = cls.__new__(cls)
        self._setup(cfg, intrinsics, inference, device)
        return self

    def _setup(self, cfg: Mast3rTrackingConfig, intrinsics: Intrinsics, inference: Mast3rInference,
               device: str | torch.device) -> None:
        self.cfg = cfg
        self.intrinsics = intrinsics
        self.device = torch.device(device)
        self.infer = inference
        self._undistorter = Undistorter(intrinsics) if intrinsics.has_distortion else None
        self.graph = KeyframeGraph(cfg.sigma_ray, cfg.sigma_dist, cfg.huber, cfg.min_match_conf, cfg.min_point_conf,
                                   cfg.use_distance_residual)
        self._reset_state()

    def _reset_state(self) -> None:
        self._kfs: dict[int, _KF] = {}
        self.graph.edges = []
        self._next_id = 0
        self._last_kf: int | None = None
        self._T_kf_f = torch.eye(4, dtype=torch.float64)
        self._idx_init: torch.Tensor | None = None
        self._lost = False
        self._traj: list[tuple[int, float, int, np.ndarray]] = []  # (frame index, timestamp, keyframe id, T_kf)
        self._rays: torch.Tensor | None = None

    # ------------------------------------------------------------------------------------------------ geometry

    def _canon(self, X: torch.Tensor) -> torch.Tensor:
        """Network points [h, w, 3] or [h*w, 3] of a keyframe-sized image -> [h*w, 3] (on calibrated rays)."""
        X = X.reshape(-1, 3).float()
        if not self.cfg.calibrated:
            return X
        return constrain_to_rays(X, self._rays)

    def _ensure_rays(self, intr: Intrinsics) -> None:
        if self._rays is None or self._rays.shape[0] != intr.width * intr.height:
            K = torch.as_tensor(intr.K, dtype=torch.float32, device=self.device)
            self._rays = pixel_rays(K, intr.height, intr.width)

    def _encoding(self, kf: _KF) -> Encoded:
        if kf.enc is None:
            kf.enc = self.infer.encode(image_tensor(kf.image, self.device))
        if kf.gdesc is None:
            kf.gdesc = pooled_descriptor(kf.enc.feat)
        return kf.enc

    # ------------------------------------------------------------------------------------------------ protocol

    def track(self, frame: Frame) -> TrackResult:
        if frame.intrinsics != self.intrinsics:
            raise ValueError(f"frame {frame.index} has intrinsics {frame.intrinsics}, the frontend was built for "
                             f"{self.intrinsics}")
        ni = prepare_image(frame.image, frame.intrinsics, self.cfg.image_size, self.device, self._undistorter)
        self._ensure_rays(ni.intrinsics)
        enc = self.infer.encode(ni.tensor)
        if not self._kfs:
            return self._initialise(frame, ni, enc)
        if self._lost:
            return self._relocalise(frame, ni, enc)
        return self._track(frame, ni, enc)

    def trajectory(self) -> list[tuple[int, float, np.ndarray]]:
        return [(i, t, self._kfs[k].T_wc @ T) for i, t, k, T in self._traj if k in self._kfs]

    def keyframes(self) -> list[Keyframe]:
        return [self._public(kf) for kf in self._kfs.values()]

    # ------------------------------------------------------------------------------------------------ steps

    def _initialise(self, frame: Frame, ni, enc: Encoded) -> TrackResult:
        out = self.infer.mono(enc)
        kf = self._add_keyframe(frame, ni, enc, out, np.eye(4))
        self._record(frame, kf.id, np.eye(4))
        return TrackResult(frame.index, frame.timestamp, np.eye(4), TrackStatus.INITIALIZING,
                           new_keyframe=self._public(kf), info={"keyframe_id": kf.id})

    def _track(self, frame: Frame, ni, enc: Encoded) -> TrackResult:
        cfg = self.cfg
        kf = self._kfs[self._last_kf]
        of, ok = self.infer.decode(enc, self._encoding(kf))  # frame and keyframe, both in the frame's camera
        m = match_pointmaps(of.pts3d, ok.pts3d, of.desc, ok.desc, self._idx_init, cfg.match_iterations,
                            cfg.match_max_dist, cfg.match_refine_radius, cfg.match_dilation_max)
        idx, valid = m.idx[0], m.valid[0]
        q = torch.sqrt(of.desc_conf.reshape(-1)[idx] * ok.desc_conf.reshape(-1))
        Xf = self._canon(of.pts3d)
        Cf = of.conf.reshape(-1)
        valid_kf = valid & (q > cfg.min_match_conf)
        valid_opt = valid_kf & (Cf[idx] > cfg.min_point_conf) & (kf.avg_conf() > cfg.min_point_conf)
        frac = float(valid_opt.float().mean())
        info: dict[str, Any] = {"keyframe_id": kf.id, "valid_fraction": frac}
        if frac < cfg.min_valid_fraction or int(valid_opt.sum()) < 8:
            return self._lose(frame, info)
        try:
            sol = solve_sim3_ray_dist(Xf[idx], kf.X, q, valid_opt, self._T_kf_f, cfg.sigma_ray, cfg.sigma_dist,
                                      cfg.huber, cfg.gn_iterations, cfg.use_distance_residual)
        except (RuntimeError, ValueError, FloatingPointError) as e:  # singular system or divergence
            info["error"] = str(e)
            return self._lose(frame, info)
        T_kf = sol.T
        # fuse: the keyframe's points as predicted with the frame, moved into the keyframe's camera
        Xk_new = transform_points(T_kf.float(), ok.pts3d.reshape(-1, 3).float())
        if cfg.calibrated:
            Xk_new = constrain_to_rays(Xk_new, self._rays)
        kf.X, kf.C = fuse_pointmap(kf.X, kf.C, Xk_new, ok.conf.reshape(-1).float())
        kf.n += 1
        match_frac = float(valid_kf.float().mean())
        unique_frac = match_fractions(idx, valid)[1]  # distinct frame pixels among the geometric matches
        info.update(match_fraction=match_frac, unique_fraction=unique_frac, gn_iterations=sol.iterations)
        T_wf = kf.T_wc @ T_kf.cpu().numpy()
        if min(match_frac, unique_frac) >= cfg.keyframe_threshold:
            self._idx_init = idx[None].clone()
            self._T_kf_f = T_kf
            self._record(frame, kf.id, T_kf.cpu().numpy())
            return TrackResult(frame.index, frame.timestamp, T_wf, TrackStatus.TRACKING, info=info)
        new = self._add_keyframe(frame, ni, enc, of, T_wf)
        self._idx_init, self._T_kf_f = None, torch.eye(4, dtype=torch.float64)
        moved = self._connect_and_optimise(new, [kf.id])
        self._record(frame, new.id, np.eye(4))
        info["keyframe_id"] = new.id
        return TrackResult(frame.index, frame.timestamp, new.T_wc.copy(), TrackStatus.TRACKING,
                           new_keyframe=self._public(new), moved_keyframes=moved, info=info)

    def _lose(self, frame: Frame, info: dict[str, Any]) -> TrackResult:
        self._lost = True
        self._idx_init = None
        kf_id = self._traj[-1][2]
        T_rel = self._traj[-1][3]
        self._record(frame, kf_id, T_rel)
        return TrackResult(frame.index, frame.timestamp, self._kfs[kf_id].T_wc @ T_rel, TrackStatus.LOST, info=info)

    def _relocalise(self, frame: Frame, ni, enc: Encoded) -> TrackResult:
        cfg = self.cfg
        g = pooled_descriptor(enc.feat)
        db = {k: (kf.gdesc if kf.gdesc is not None else pooled_descriptor(self._encoding(kf).feat))
              for k, kf in self._kfs.items()}
        cands = retrieve(g, db, max(1, cfg.loop_candidates), cfg.loop_min_similarity)
        info: dict[str, Any] = {"relocalisation_candidates": [c for c, _ in cands]}
        if cands:
            out = self.infer.mono(enc)
            trial = self._make_kf(frame, ni, enc, out, self._kfs[cands[0][0]].T_wc.copy())
            trial.gdesc = g
            edges = self._symmetric_edges(trial, [c for c, _ in cands])
            fracs = [e.match_fraction(cfg.min_match_conf) for e in edges]
            info["relocalisation_fractions"] = fracs
            if fracs and min(fracs) >= cfg.reloc_min_match_fraction:
                self._kfs[trial.id] = trial
                self._next_id += 1
                self._last_kf = trial.id
                for e in edges:
                    self.graph.add(e)
                moved = self._optimise(exclude=trial.id)
                self._lost = False
                self._idx_init, self._T_kf_f = None, torch.eye(4, dtype=torch.float64)
                self._record(frame, trial.id, np.eye(4))
                info["keyframe_id"] = trial.id
                return TrackResult(frame.index, frame.timestamp, trial.T_wc.copy(), TrackStatus.RELOCALIZED,
                                   new_keyframe=self._public(trial), moved_keyframes=moved, info=info)
        kf_id, T_rel = self._traj[-1][2], self._traj[-1][3]
        self._record(frame, kf_id, T_rel)
        return TrackResult(frame.index, frame.timestamp, self._kfs[kf_id].T_wc @ T_rel, TrackStatus.LOST, info=info)

    # ------------------------------------------------------------------------------------------------ keyframes

    def _make_kf(self, frame: Frame, ni, enc: Encoded, out: PairOutput, T_wc: np.ndarray) -> _KF:
        return _KF(self._next_id, frame.index, frame.timestamp, ni.image, ni.intrinsics, np.asarray(T_wc, float),
                   self._canon(out.pts3d[0]), out.conf[0].reshape(-1).float().clone(), 1, enc)

    def _add_keyframe(self, frame: Frame, ni, enc: Encoded, out: PairOutput, T_wc: np.ndarray) -> _KF:
        kf = self._make_kf(frame, ni, enc, out, T_wc)
        kf.gdesc = pooled_descriptor(enc.feat)
        self._kfs[kf.id] = kf
        self._next_id += 1
        self._last_kf = kf.id
        return kf

    def _symmetric_edges(self, kf: _KF, others: list[int]) -> list[Edge]:
        """Batched symmetric inference and matching between ``kf`` and each of ``others``."""
        if not others:
            return []
        cfg = self.cfg
        ei = stack_encoded([self._encoding(kf)] * len(others))
        ej = stack_encoded([self._encoding(self._kfs[o]) for o in others])
        o_ii, o_ji = self.infer.decode(ei, ej)  # in camera i (the new keyframe)
        o_jj, o_ij = self.infer.decode(ej, ei)  # in camera j (the others)
        m_j = match_pointmaps(o_ii.pts3d, o_ji.pts3d, o_ii.desc, o_ji.desc, None, cfg.match_iterations,
                              cfg.match_max_dist, cfg.match_refine_radius, cfg.match_dilation_max)
        m_i = match_pointmaps(o_jj.pts3d, o_ij.pts3d, o_jj.desc, o_ij.desc, None, cfg.match_iterations,
                              cfg.match_max_dist, cfg.match_refine_radius, cfg.match_dilation_max)
        B = len(others)
        Q_ii, Q_ji = o_ii.desc_conf.reshape(B, -1), o_ji.desc_conf.reshape(B, -1)
        Q_jj, Q_ij = o_jj.desc_conf.reshape(B, -1), o_ij.desc_conf.reshape(B, -1)
        edges = []
        for b, o in enumerate(others):
            q_j = torch.sqrt(Q_ii[b][m_j.idx[b]] * Q_ji[b])
            q_i = torch.sqrt(Q_jj[b][m_i.idx[b]] * Q_ij[b])
            edges.append(Edge(kf.id, o, m_j.idx[b], m_j.valid[b], q_j, m_i.idx[b], m_i.valid[b], q_i))
        return edges

    def _connect_and_optimise(self, new: _KF, previous: list[int]) -> dict[int, np.ndarray]:
        """Edges to the previous keyframe and retrieved loop candidates, then the global optimisation."""
        cfg = self.cfg
        db = {k: kf.gdesc for k, kf in self._kfs.items() if k != new.id and kf.gdesc is not None}
        loops = retrieve(new.gdesc, db, cfg.loop_candidates, cfg.loop_min_similarity, exclude=set(previous))
        cands = previous + [k for k, _ in loops if not self.graph.has_edge(new.id, k)]
        for e in self._symmetric_edges(new, cands):
            if e.j in previous or e.match_fraction(cfg.min_match_conf) >= cfg.backend_min_match_fraction:
                self.graph.add(e)
        return self._optimise(exclude=new.id)

    def _optimise(self, exclude: int) -> dict[int, np.ndarray]:
        """Global Gauss-Newton over the keyframes in the graph; returns the moved keyframes except ``exclude``."""
        ids = sorted({k for e in self.graph.edges for k in (e.i, e.j)})
        if len(ids) < 2:
            return {}
        poses = {k: self._kfs[k].T_wc for k in ids}
        new, _ = self.graph.optimise(poses, {k: self._kfs[k].X for k in ids},
                                     {k: self._kfs[k].avg_conf() for k in ids}, fixed=min(self._kfs),
                                     iterations=self.cfg.backend_iterations)
        moved = {}
        for k, T in new.items():
            if np.abs(T - self._kfs[k].T_wc).max() > _MOVE_EPS:
                self._kfs[k].T_wc = T
                if k != exclude:
                    moved[k] = T.copy()
        return moved

    def _record(self, frame: Frame, kf_id: int, T_rel: np.ndarray) -> None:
        self._traj.append((frame.index, float(frame.timestamp), kf_id, np.asarray(T_rel, dtype=np.float64)))

    def _public(self, kf: _KF) -> Keyframe:
        h, w = kf.image.shape[:2]
        X = kf.X.reshape(h, w, 3).cpu().numpy().astype(np.float32)
        C = kf.avg_conf().reshape(h, w).cpu().numpy().astype(np.float32)
        ok = np.isfinite(X).all(-1) & (X[..., 2] > 0) & np.isfinite(C)
        return Keyframe(kf.id, kf.frame_index, kf.timestamp, kf.image.copy(), kf.intrinsics, kf.T_wc.copy(),
                        np.where(ok[..., None], X, 0).astype(np.float32), np.where(ok, C, 0).astype(np.float32))

    # ------------------------------------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        kfs = [{"id": k.id, "frame_index": k.frame_index, "timestamp": k.timestamp, "image": k.image,
                "intrinsics": k.intrinsics.to_dict(), "T_wc": k.T_wc, "X": k.X.cpu().numpy(),
                "C": k.C.cpu().numpy(), "n": k.n} for k in self._kfs.values()]
        traj = {"index": np.array([t[0] for t in self._traj], np.int64),
                "timestamp": np.array([t[1] for t in self._traj], np.float64),
                "keyframe": np.array([t[2] for t in self._traj], np.int64),
                "T_rel": np.array([t[3] for t in self._traj], np.float64).reshape(-1, 4, 4)}
        return {"version": 1, "intrinsics": self.intrinsics.to_dict(), "keyframes": kfs,
                "graph": self.graph.state_dict(), "trajectory": traj,
                "tracker": {"next_id": self._next_id, "last_kf": self._last_kf, "lost": self._lost,
                            "T_kf_f": self._T_kf_f.cpu().numpy(),
                            "idx_init": None if self._idx_init is None else self._idx_init.cpu().numpy()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("version") != 1:
            raise ValueError(f"unsupported MASt3R frontend state version {state.get('version')!r}")
        if Intrinsics.from_dict(state["intrinsics"]) != self.intrinsics:
            raise ValueError("state was saved for other intrinsics")
        self._reset_state()
        dev = self.device
        for d in state["keyframes"]:
            kf = _KF(int(d["id"]), int(d["frame_index"]), float(d["timestamp"]), np.asarray(d["image"], np.uint8),
                     Intrinsics.from_dict(d["intrinsics"]), np.asarray(d["T_wc"], np.float64),
                     torch.as_tensor(np.asarray(d["X"]), device=dev).float(),
                     torch.as_tensor(np.asarray(d["C"]), device=dev).float(), int(d["n"]))
            self._kfs[kf.id] = kf
            self._ensure_rays(kf.intrinsics)
        self.graph.load_state_dict(state["graph"], dev)
        t = state["trajectory"]
        self._traj = [(int(i), float(ts), int(k), np.asarray(T, np.float64))
                      for i, ts, k, T in zip(t["index"], t["timestamp"], t["keyframe"], np.asarray(t["T_rel"]))]
        tr = state["tracker"]
        self._next_id = int(tr["next_id"])
        self._last_kf = None if tr["last_kf"] is None else int(tr["last_kf"])
        self._lost = bool(tr["lost"])
        self._T_kf_f = torch.as_tensor(np.asarray(tr["T_kf_f"]), dtype=torch.float64)
        self._idx_init = None if tr["idx_init"] is None else torch.as_tensor(np.asarray(tr["idx_init"]),
                                                                               device=dev).long()
