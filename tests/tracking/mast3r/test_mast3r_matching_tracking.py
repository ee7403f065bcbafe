"""Iterative projective matching and Sim(3) Gauss-Newton on analytic pointmaps with known poses."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mast3r_scene import to_t, two_views, world_descriptors

from omgs_engine.lie import inv_pose, se3_exp
from omgs_engine.tracking.mast3r.matching import iterative_projective_match, match_pointmaps
from omgs_engine.tracking.mast3r.tracker import fuse_pointmap, match_fractions, solve_sim3_ray_dist, transform_points


def _true_matches(Xj_in_i: np.ndarray, K: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Projection of view j's points into view i: pixel (x, y) and visibility."""
    z = Xj_in_i[..., 2]
    u = K[0, 0] * Xj_in_i[..., 0] / z + K[0, 2]
    v = K[1, 1] * Xj_in_i[..., 1] / z + K[1, 2]
    inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    return np.stack([u, v], -1), inside


@pytest.fixture(scope="module")
def views():
    fi, fj, Xi, Xj, K = two_views(seed=3, i=0, j=15)
    T_ij = inv_pose(fi.gt_T_wc) @ fj.gt_T_wc  # camera j -> camera i
    Xj_in_i = Xj @ T_ij[:3, :3].T + T_ij[:3, 3]
    return fi, fj, Xi, Xj, Xj_in_i, T_ij, K


def test_projective_match_recovers_true_correspondences(views):
    _, _, Xi, _, Xj_in_i, _, K = views
    h, w = Xi.shape[:2]
    uv, inside = _true_matches(Xj_in_i, K, h, w)
    # visible and not occluded in view i
    ui, vi = np.clip(np.round(uv[..., 0]), 0, w - 1).astype(int), np.clip(np.round(uv[..., 1]), 0, h - 1).astype(int)
    unocc = inside & (np.abs(Xi[vi, ui, 2] - Xj_in_i[..., 2]) < 0.05 * Xj_in_i[..., 2])
    p, valid = iterative_projective_match(to_t(Xi)[None], to_t(Xj_in_i).reshape(1, -1, 3), iterations=10)
    err = np.linalg.norm(p[0].numpy().reshape(h, w, 2) - uv, axis=-1)
    good = unocc & valid[0].numpy().reshape(h, w)
    assert unocc.mean() > 0.5
    lin = np.arange(h * w)
    ident_err = np.linalg.norm(np.stack([lin % w, lin // w], -1).reshape(h, w, 2) - uv, axis=-1)
    assert np.median(ident_err[unocc]) > 2.0, "the start (identity) must be far from the answer"
    # the continuous solution lands within a pixel of the true projection for nearly every unoccluded point
    assert np.mean(err[good] < 1.0) > 0.9, np.median(err[good])


def test_full_matcher_with_noise_outliers_and_descriptors(views, rng):
    fi, fj, Xi, Xj, Xj_in_i, _, K = views
    h, w = Xi.shape[:2]
    uv, inside = _true_matches(Xj_in_i, K, h, w)
    Xw_i = Xi @ fi.gt_T_wc[:3, :3].T + fi.gt_T_wc[:3, 3]
    Xw_j = Xj @ fj.gt_T_wc[:3, :3].T + fj.gt_T_wc[:3, 3]
    Di, Dj = world_descriptors(Xw_i), world_descriptors(Xw_j)
    noisy = Xj_in_i * (1 + 0.003 * rng.normal(size=Xj_in_i.shape[:2] + (1,)))
    out = rng.random(size=(h, w)) < 0.1
    noisy[out] += rng.normal(size=(out.sum(), 3)) * 1.0  # 10% gross outliers
    res = match_pointmaps(to_t(Xi)[None], to_t(noisy)[None], to_t(Di)[None], to_t(Dj)[None],
                          iterations=10, max_dist=0.1, radius=2, dilation_max=2)
    idx, valid = res.idx[0].numpy().reshape(h, w), res.valid[0].numpy().reshape(h, w)
    uv_m = np.stack([idx % w, idx // w], -1)
    err = np.linalg.norm(uv_m - uv, axis=-1)
    ok = valid & inside & ~out
    assert valid[out].mean() < 0.2, "outliers must mostly be rejected by the 3D distance test"
    assert ok.sum() > 0.4 * h * w
    assert np.mean(err[ok] <= 1.5) > 0.85


def _sim3(R_xi: np.ndarray, s: float) -> np.ndarray:
    T = se3_exp(R_xi)
    T[:3, :3] *= s
    return T


def test_gauss_newton_recovers_known_sim3(views, rng):
    _, _, _, Xj, Xj_in_i, T_ij, _ = views
    # keyframe k = view i; frame f = view j expressed with an unknown scale 0.7 (monocular)
    s_true = 0.7
    T_kf_true = T_ij.copy()
    T_kf_true[:3, :3] *= 1 / s_true  # X_k = T_kf (s_true X_j)
    X_f = (Xj * s_true).reshape(-1, 3)
    X_k = Xj_in_i.reshape(-1, 3) * (1 + 0.001 * rng.normal(size=(X_f.shape[0], 1)))
    n = X_f.shape[0]
    out = rng.random(n) < 0.15
    X_k[out] += rng.normal(size=(out.sum(), 3)) * 0.5
    q = torch.full((n,), 2.0, dtype=torch.float64)
    valid = torch.ones(n, dtype=torch.bool)
    T_init = torch.as_tensor(_sim3(np.array([0.05, -0.04, 0.03, 0.04, -0.03, 0.05]), 1.2) @ T_kf_true)
    sol = solve_sim3_ray_dist(to_t(X_f, torch.float64), to_t(X_k, torch.float64), q, valid, T_init,
                              iterations=50, rel_tol=1e-10, step_tol=1e-10)
    T = sol.T.numpy()
    assert np.abs(np.cbrt(np.linalg.det(T[:3, :3])) - 1 / s_true) < 0.01
    assert np.linalg.norm(T[:3, 3] - T_kf_true[:3, 3]) < 0.01
    assert np.abs(T[:3, :3] - T_kf_true[:3, :3]).max() < 0.01
    # the residual at the solution is at the noise level
    p = transform_points(sol.T, to_t(X_f, torch.float64)).numpy()
    assert np.median(np.linalg.norm(p - X_k, axis=-1)[~out]) < 0.01


def test_match_fractions_and_fusion():
    idx = torch.tensor([0, 0, 1, 2, 3, 3])
    valid = torch.tensor([True, True, True, False, True, True])
    m, u = match_fractions(idx, valid)
    assert m == pytest.approx(5 / 6) and u == pytest.approx(3 / 6)
    X, C = torch.zeros(2, 3), torch.tensor([1.0, 3.0])
    Xn, Cn = torch.ones(2, 3), torch.tensor([3.0, 1.0])
    Xf, Cf = fuse_pointmap(X, C, Xn, Cn)
    assert torch.allclose(Xf[:, 0], torch.tensor([0.75, 0.25])) and torch.allclose(Cf, torch.tensor([4.0, 4.0]))


def test_matcher_indices_feed_gauss_newton_as_the_frontend_does(views, rng):
    """Frame f = view j (its own pointmap, unknown scale 1.3), keyframe k = view i. The network's second output is the
    keyframe's points in the frame's camera; matching gives, per keyframe pixel, a frame pixel; GN on
    (X_f[idx], X_k) recovers T_kf."""
    _, _, Xi, Xj, _, T_ij, _ = views
    h, w = Xi.shape[:2]
    s = 1.3
    T_ji = inv_pose(T_ij)
    X_ff = Xj * s  # frame pointmap, frame camera, scaled
    X_kf = (Xi @ T_ji[:3, :3].T + T_ji[:3, 3]) * s  # keyframe points in the frame camera
    X_kf = X_kf * (1 + 0.002 * rng.normal(size=(h, w, 1)))
    D = world_descriptors(np.zeros((h, w, 3)))  # uninformative descriptors: refinement off
    m = match_pointmaps(to_t(X_ff)[None], to_t(X_kf)[None], to_t(D)[None], to_t(D)[None], radius=0)
    idx, valid = m.idx[0], m.valid[0]
    assert valid.float().mean() > 0.5
    q = torch.full((h * w,), 2.0, dtype=torch.float64)
    X_k = to_t(Xi.reshape(-1, 3), torch.float64)
    X_f = to_t(X_ff.reshape(-1, 3), torch.float64)[idx]
    sol = solve_sim3_ray_dist(X_f, X_k, q, valid, torch.eye(4, dtype=torch.float64), iterations=50)
    T_true = T_ij.copy()
    T_true[:3, :3] /= s  # X_k = T_ij (X_ff / s)
    T = sol.T.numpy()
    assert abs(np.cbrt(np.linalg.det(T[:3, :3])) - 1 / s) < 0.02
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.02
    match, unique = match_fractions(idx, valid)
    assert 0.5 < match <= 1 and 0.3 < unique <= 1
