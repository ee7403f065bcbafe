"""The keyframe graph closes a synthetic loop with injected drift; retrieval ranks by pooled descriptors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mast3r_scene import look_at, pointmap, to_t, world_descriptors

from omgs_engine.datasets.synthetic import camera_path, make_scene, render_view, synthetic_intrinsics
from omgs_engine.lie import inv_pose, se3_exp, so3_log
from omgs_engine.tracking.mast3r.backend import Edge, KeyframeGraph, pooled_descriptor, retrieve
from omgs_engine.tracking.mast3r.matching import match_pointmaps

N_KF = 8


def _loop_keyframes(seed: int = 5, w: int = 64, h: int = 48):
    scene = make_scene(seed)
    K = synthetic_intrinsics(w, h)
    start = camera_path(seed, 1, scene)[0]
    eye0, fwd = start[:3, 3], start[:3, 2]
    target = eye0 + 2.0 * fwd
    ax, ay = start[:3, 0], start[:3, 1]
    poses, X, D = [], [], []
    for th in np.linspace(0, 2 * np.pi, N_KF, endpoint=False):
        eye = eye0 + 0.25 * (np.cos(th) * ax + np.sin(th) * ay)
        T = look_at(eye, target)
        v = render_view(scene, T, K)
        Xc = pointmap(v.depth.astype(np.float64), K.K)
        poses.append(T)
        X.append(Xc)
        D.append(world_descriptors(Xc @ T[:3, :3].T + T[:3, 3]))
    return poses, X, D


def _edge(i, j, poses_meas_ij, X, D) -> Edge:
    """Edge from pointmaps, associations measured with relative pose T_ij (camera j -> camera i)."""
    T_ij = poses_meas_ij
    T_ji = inv_pose(T_ij)
    Xj_in_i = X[j] @ T_ij[:3, :3].T + T_ij[:3, 3]
    Xi_in_j = X[i] @ T_ji[:3, :3].T + T_ji[:3, 3]
    m_j = match_pointmaps(to_t(X[i])[None], to_t(Xj_in_i)[None], to_t(D[i])[None], to_t(D[j])[None], radius=0)
    m_i = match_pointmaps(to_t(X[j])[None], to_t(Xi_in_j)[None], to_t(D[j])[None], to_t(D[i])[None], radius=0)
    q = torch.full((X[i].shape[0] * X[i].shape[1],), 4.0)
    return Edge(i, j, m_j.idx[0], m_j.valid[0], q, m_i.idx[0], m_i.valid[0], q)


def _ate(est: dict[int, np.ndarray], gt: list[np.ndarray]) -> np.ndarray:
    return np.array([np.linalg.norm(est[k][:3, 3] - gt[k][:3, 3]) for k in range(len(gt))])


def _rot_err_deg(est: dict[int, np.ndarray], gt: list[np.ndarray]) -> np.ndarray:
    out = []
    for k in range(len(gt)):
        R = est[k][:3, :3] / np.cbrt(np.linalg.det(est[k][:3, :3]))
        out.append(np.degrees(np.linalg.norm(so3_log(R.T @ gt[k][:3, :3]))))
    return np.array(out)


def test_backend_closes_loop_with_drift():
    gt, X, D = _loop_keyframes()
    # every odometry edge measured with a bias of ~0.7 deg and ~4 mm: the chain drifts, the loop edge is unbiased
    bias = se3_exp(np.array([0.003, -0.002, 0.001, 0.005, 0.01, 0.005]))
    graph_odo, graph_loop = KeyframeGraph(), KeyframeGraph()
    init = {0: gt[0].copy()}
    for k in range(N_KF - 1):
        T_meas = inv_pose(gt[k]) @ gt[k + 1] @ bias
        init[k + 1] = init[k] @ T_meas
        e = _edge(k, k + 1, T_meas, X, D)
        graph_odo.add(e)
        graph_loop.add(e)
    graph_loop.add(_edge(N_KF - 1, 0, inv_pose(gt[N_KF - 1]) @ gt[0], X, D))  # the loop: measured without bias
    pts = {k: to_t(X[k].reshape(-1, 3)) for k in range(N_KF)}
    conf = {k: torch.full((X[k].shape[0] * X[k].shape[1],), 2.0) for k in range(N_KF)}

    odo, _ = graph_odo.optimise(init, pts, conf, fixed=0, iterations=10)
    closed, _ = graph_loop.optimise(init, pts, conf, fixed=0, iterations=10)
    drift, r_odo, r_closed = _rot_err_deg(init, gt), _rot_err_deg(odo, gt), _rot_err_deg(closed, gt)
    assert drift.max() > 4.0, "the injected rotation drift must be substantial"
    assert r_odo.max() > 0.8 * drift.max(), "without the loop edge the drift stays"
    assert r_closed.max() < 0.25 * drift.max(), (drift.max(), r_odo.max(), r_closed.max())
    # positions: the loop does not make them worse (scale and translation are weakly observed at this baseline)
    assert np.sqrt(np.mean(_ate(closed, gt) ** 2)) <= np.sqrt(np.mean(_ate(init, gt) ** 2)) + 0.01
    assert np.allclose(closed[0], gt[0]), "the first keyframe is fixed"


def test_edge_state_roundtrip():
    gt, X, D = _loop_keyframes()
    e = _edge(0, 1, inv_pose(gt[0]) @ gt[1], X, D)
    e2 = Edge.from_arrays(e.to_arrays())
    assert (e2.i, e2.j) == (0, 1) and torch.equal(e2.idx_j2i, e.idx_j2i) and torch.equal(e2.valid_i, e.valid_i)
    assert 0.3 < e.match_fraction(1.5) <= 1.0


def test_retrieval_ranks_by_pooled_descriptor():
    g = torch.Generator().manual_seed(0)
    base = [torch.randn(40, 16, generator=g) for _ in range(4)]
    db = {k: pooled_descriptor(b) for k, b in enumerate(base)}
    query = pooled_descriptor(base[2] + 0.1 * torch.randn(40, 16, generator=g))
    top = retrieve(query, db, k=2, min_similarity=-1.0)
    assert top[0][0] == 2 and top[0][1] > 0.9 and len(top) == 2
    assert retrieve(query, db, k=2, min_similarity=-1.0, exclude={2})[0][0] != 2
    assert all(s >= 0.95 for _, s in retrieve(query, db, k=4, min_similarity=0.95))


def test_batched_optimiser_equals_the_per_edge_reference():
    gt, X, D = _loop_keyframes()
    bias = se3_exp(np.array([0.003, -0.002, 0.001, 0.005, 0.01, 0.005]))
    g = KeyframeGraph()
    init = {0: gt[0].copy()}
    for k in range(N_KF - 1):
        T_meas = inv_pose(gt[k]) @ gt[k + 1] @ bias
        init[k + 1] = init[k] @ T_meas
        g.add(_edge(k, k + 1, T_meas, X, D))
    g.add(_edge(N_KF - 1, 0, inv_pose(gt[N_KF - 1]) @ gt[0], X, D))
    pts = {k: to_t(X[k].reshape(-1, 3)) for k in range(N_KF)}
    conf = {k: torch.full((X[k].shape[0] * X[k].shape[1],), 2.0) for k in range(N_KF)}
    fast, c_fast = g.optimise(init, pts, conf, fixed=0, iterations=3, max_points=3 * 64 * 48)  # several chunks
    ref, c_ref = g.optimise_reference(init, pts, conf, fixed=0, iterations=3)
    assert c_fast == pytest.approx(c_ref, rel=1e-6)
    for k in range(N_KF):
        np.testing.assert_allclose(fast[k], ref[k], atol=1e-8)
