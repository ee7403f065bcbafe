"""Two-view geometry, triangulation and pose refinement on hand-made scenes with known answers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from omgs_engine.lie import hat, make_pose, se3_exp, so3_exp, so3_log
from omgs_engine.tracking.classical import geometry as geometry_mod
from omgs_engine.tracking.classical import twoview as twoview_mod
from omgs_engine.tracking.classical.geometry import (
    bearings,
    check_triangulated,
    orthonormalize,
    parallax_deg,
    project,
    projection_jacobian_point,
    projection_jacobian_pose,
    refine_pose,
    rotation_between,
    solve_pnp,
    triangulate,
)
from omgs_engine.tracking.classical.twoview import two_view_init

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])


def _scene(rng, n=300):
    """Points in front of the reference camera (depth 2-6 m)."""
    uv = rng.uniform([10, 10], [310, 230], (n, 2))
    z = rng.uniform(2.0, 6.0, n)
    return np.stack([(uv[:, 0] - 160) / 300 * z, (uv[:, 1] - 120) / 300 * z, z], 1)


def _T_cw(rot, t):
    return make_pose(so3_exp(np.asarray(rot, float)), t)


def test_project_known_answer():
    uv, z = project(np.eye(4), np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0]]), K)
    np.testing.assert_allclose(uv, [[160, 120], [310, 45]])
    np.testing.assert_allclose(z, [2, 2])


def test_triangulate_exact(rng):
    X = _scene(rng)
    T2 = _T_cw([0.02, -0.05, 0.01], [-0.3, 0.02, 0.05])
    uv1, _ = project(np.eye(4), X, K)
    uv2, _ = project(T2, X, K)
    np.testing.assert_allclose(triangulate(np.eye(4), T2, uv1, uv2, K), X, atol=1e-6)
    ok = check_triangulated(np.eye(4), T2, X, uv1, uv2, K, 1.0, 0.0)
    assert ok.all()


def test_cheirality_and_parallax_checks():
    X = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0]])
    T2 = _T_cw([0, 0, 0], [-0.2, 0, 0])
    # the angle at (0, 0, 2) between rays from (0,0,0) and (0.2,0,0): atan(0.1)
    np.testing.assert_allclose(parallax_deg(np.eye(4), T2, X[:1]), np.degrees(np.arctan(0.1)), rtol=1e-9)
    uv1, _ = project(np.eye(4), X, K)
    uv2, _ = project(T2, X, K)
    ok = check_triangulated(np.eye(4), T2, X, uv1, uv2, K, 1.0, 0.0)
    assert ok.tolist() == [True, False]  # the point behind the cameras fails cheirality
    assert not check_triangulated(np.eye(4), T2, X[:1], uv1[:1], uv2[:1], K, 1.0, 10.0)[0]  # 5.7 deg < 10


def test_two_view_init_recovers_motion(rng):
    X = _scene(rng)
    R_true = so3_exp(np.array([0.03, -0.08, 0.02]))
    t_true = np.array([-0.4, 0.05, 0.1])
    T21 = make_pose(R_true, t_true)
    uv1, _ = project(np.eye(4), X, K)
    uv2, _ = project(T21, X, K)
    uv1 = uv1 + rng.normal(0, 0.3, uv1.shape)
    uv2 = uv2 + rng.normal(0, 0.3, uv2.shape)
    uv2[:20] = rng.uniform([0, 0], [320, 240], (20, 2))  # outliers
    res = two_view_init(uv1, uv2, K, min_inliers=60, min_parallax_deg=1.0)
    assert res is not None
    assert np.degrees(np.linalg.norm(so3_log(res.T21[:3, :3].T @ R_true))) < 0.3
    t_dir = res.T21[:3, 3] / np.linalg.norm(res.T21[:3, 3])
    assert t_dir @ (t_true / np.linalg.norm(t_true)) > 0.999
    assert np.median(res.points[:, 2]) == pytest.approx(1.0)  # scale fixed by the first pair: median depth 1
    # up to that scale the points are the true ones
    s = np.median(X[res.index, 2])
    assert np.median(np.linalg.norm(res.points * s - X[res.index], axis=1) / X[res.index, 2]) < 0.02
    assert not np.isin(np.arange(20), res.index).any()


def test_two_view_init_refuses_pure_rotation(rng):
    X = _scene(rng)
    T21 = make_pose(so3_exp(np.array([0.05, 0.12, -0.03])), np.zeros(3))
    uv1, _ = project(np.eye(4), X, K)
    uv2, _ = project(T21, X, K)
    uv1 = uv1 + rng.normal(0, 0.3, uv1.shape)
    uv2 = uv2 + rng.normal(0, 0.3, uv2.shape)
    assert two_view_init(uv1, uv2, K, min_inliers=60, min_parallax_deg=1.0) is None


def test_two_view_init_needs_enough_points(rng):
    X = _scene(rng, 30)
    uv1, _ = project(np.eye(4), X, K)
    uv2, _ = project(_T_cw([0, 0.05, 0], [-0.5, 0, 0]), X, K)
    assert two_view_init(uv1, uv2, K, min_inliers=60, min_parallax_deg=1.0) is None


def test_refine_pose_and_pnp_with_outliers(rng):
    X = _scene(rng)
    T_true = _T_cw([0.05, -0.02, 0.1], [0.3, -0.1, 0.2])
    uv, _ = project(T_true, X, K)
    uv = uv + rng.normal(0, 0.2, uv.shape)
    uv[:40] += rng.uniform(20, 60, (40, 2))
    start = _T_cw([0.07, -0.03, 0.12], [0.35, -0.05, 0.15])
    T, inl = refine_pose(start, X, uv, K, huber_px=2.0, iterations=15, inlier_px=2.0)
    assert np.abs(T - T_true).max() < 5e-3
    assert not inl[:40].any() and inl[40:].mean() > 0.95
    sol = solve_pnp(X, uv, K, None, 2.0)
    assert sol is not None and np.abs(sol[0] - T_true).max() < 5e-3 and not sol[1][:40].any()
    assert solve_pnp(X[:5], uv[:5], K, None, 2.0) is None


def test_rotation_between_and_orthonormalize(rng):
    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    b1 = bearings(rng.uniform([0, 0], [320, 240], (50, 2)), K)
    np.testing.assert_allclose(rotation_between(b1, b1 @ R.T), R, atol=1e-10)
    T = make_pose(R, [1, 2, 3])
    T[:3, :3] *= 1.0 + 1e-3  # drifted off SO(3)
    To = orthonormalize(T)
    np.testing.assert_allclose(To[:3, :3] @ To[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(To[:3, :3], R, atol=1e-9)


def test_refine_pose_with_rays_at_infinity(rng):
    """Four map points cannot hold a pose against noise alone; rays of tracked features (points at infinity) pin the
    rotation, the points the translation."""
    X = _scene(rng, 4)
    T_true = _T_cw([0.02, 0.15, -0.03], [0.05, 0.0, 0.02])
    uv, _ = project(T_true, X, K)
    rays_cam = bearings(rng.uniform([10, 10], [310, 230], (200, 2)), K)  # far features, in the true camera
    d_w = rays_cam @ T_true[:3, :3]  # world directions: R_wc b = R_cw^T b
    uv_d, _ = project(make_pose(T_true[:3, :3], np.zeros(3)), d_w * 1e6, K)
    start = _T_cw([0.0, 0.1, 0.0], [0.0, 0.0, 0.0])
    T, inl = refine_pose(start, X, uv, K, 2.0, 20, 2.0, directions=d_w, uv_directions=uv_d)
    assert inl.all()
    assert np.degrees(np.linalg.norm(so3_log(T[:3, :3].T @ T_true[:3, :3]))) < 0.01
    np.testing.assert_allclose(T[:3, 3], T_true[:3, 3], atol=1e-4)


def test_orthonormalize_batches(rng):
    T = np.stack([make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for _ in range(4)])
    T[:, :3, :3] += rng.normal(size=(4, 3, 3)) * 1e-3
    batch = orthonormalize(T)
    for Ti, Bi in zip(T, batch):
        np.testing.assert_allclose(orthonormalize(Ti), Bi, atol=1e-15)
        assert abs(np.linalg.det(Bi[:3, :3]) - 1) < 1e-12 and (Bi[3] == [0, 0, 0, 1]).all()


def test_pose_jacobian_is_the_chain_rule_and_matches_finite_differences(rng):
    p = np.c_[rng.normal(size=(20, 2)), rng.uniform(1.0, 4.0, 20)]
    J = projection_jacobian_pose(p, 300.0, 280.0)
    chain = projection_jacobian_point(p, 300.0, 280.0) @ np.concatenate(
        [np.broadcast_to(np.eye(3), (20, 3, 3)), -np.stack([hat(q) for q in p])], axis=2)
    np.testing.assert_allclose(J, chain, atol=1e-9)
    Kp = np.array([[300.0, 0, 0], [0, 280.0, 0], [0, 0, 1]])
    eps = 1e-6
    for k in range(6):  # left perturbation exp(delta) acting on the camera-frame point
        d = np.zeros(6)
        d[k] = eps
        plus, _ = project(se3_exp(d), p, Kp)
        minus, _ = project(se3_exp(-d), p, Kp)
        np.testing.assert_allclose((plus - minus) / (2 * eps), J[:, :, k], rtol=1e-5, atol=1e-4)


def test_two_view_init_without_motion_is_no_pair(rng):
    """The same frame twice (a still camera, frozen noise): OpenCV's five-point solver failed an internal assertion
    (cv2.error out of solvePoly) and the frame was answered as an engine error; it is a pair with no baseline."""
    uv = rng.uniform([10, 10], [310, 230], (300, 2))
    for uv2 in (uv.copy(), uv + 1e-9, uv + rng.normal(0, 0.01, uv.shape)):
        assert two_view_init(uv, uv2, K, min_inliers=60, min_parallax_deg=1.0) is None


def _raise_cv2(*a, **k):
    raise cv2.error("OpenCV: (-215:Assertion failed) a degenerate sample")


def test_opencv_failures_on_degenerate_samples_mean_no_model(rng, monkeypatch):
    X = _scene(rng)
    uv1, _ = project(np.eye(4), X, K)
    uv2, _ = project(_T_cw([0.03, -0.08, 0.02], [-0.4, 0.05, 0.1]), X, K)
    monkeypatch.setattr(twoview_mod.cv2, "findEssentialMat", _raise_cv2)
    assert two_view_init(uv1, uv2, K, min_inliers=60, min_parallax_deg=1.0) is None
    monkeypatch.undo()
    monkeypatch.setattr(twoview_mod.cv2, "recoverPose", _raise_cv2)
    assert two_view_init(uv1, uv2, K, min_inliers=60, min_parallax_deg=1.0) is None
    monkeypatch.undo()
    monkeypatch.setattr(geometry_mod.cv2, "solvePnPRansac", _raise_cv2)
    assert solve_pnp(X, uv2, K, None, 2.0) is None
