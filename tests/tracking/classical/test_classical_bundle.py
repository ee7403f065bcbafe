"""Local bundle adjustment (LM + Schur complement + Huber) on a hand-made multi-view scene."""

from __future__ import annotations

import numpy as np

from omgs_engine.lie import make_pose, se3_exp, so3_exp
from omgs_engine.tracking.classical.bundle import bundle_adjust, huber_cost
from omgs_engine.tracking.classical.geometry import project

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])


def _problem(rng, n_cams=5, n_pts=150):
    X = np.stack([rng.uniform(-1.5, 1.5, n_pts), rng.uniform(-1, 1, n_pts), rng.uniform(3, 6, n_pts)], 1)
    poses = np.stack([make_pose(so3_exp(np.array([0.0, -0.03 * i, 0.01 * i])), [-0.15 * i, 0.02 * i, 0.0])
                      for i in range(n_cams)])
    ci, pi, uv = [], [], []
    for c in range(n_cams):
        p, _ = project(poses[c], X, K)
        for j in range(n_pts):
            ci.append(c)
            pi.append(j)
            uv.append(p[j])
    return poses, X, np.array(ci), np.array(pi), np.array(uv)


def test_huber_cost_known_answer():
    np.testing.assert_allclose(huber_cost(np.array([1.0, 3.0]), 2.0), [0.5, 2.0 * (3.0 - 1.0)])


def test_bundle_adjust_recovers_truth(rng):
    poses, X, ci, pi, uv = _problem(rng)
    noisy = poses.copy()
    for c in range(2, len(poses)):
        noisy[c] = se3_exp(rng.normal(0, 0.01, 6)) @ poses[c]
    Xn = X + rng.normal(0, 0.05, X.shape)
    fixed = np.array([True, True, False, False, False])  # two fixed cameras fix the gauge, scale included
    res = bundle_adjust(noisy, Xn, ci, pi, uv, K, fixed, huber_px=2.0, iterations=30)
    assert res.final_cost < 1e-3 * res.initial_cost
    np.testing.assert_allclose(res.poses, poses, atol=1e-5)
    np.testing.assert_allclose(res.points, X, atol=1e-4)
    np.testing.assert_array_equal(res.poses[:2], noisy[:2])  # fixed cameras did not move
    assert res.inlier.all()


def test_bundle_adjust_flags_outliers(rng):
    poses, X, ci, pi, uv = _problem(rng)
    uv = uv + rng.normal(0, 0.3, uv.shape)
    bad = rng.choice(len(uv), 30, replace=False)
    uv[bad] += rng.uniform(15, 40, (30, 2))
    noisy = poses.copy()
    noisy[2:] = np.stack([se3_exp(rng.normal(0, 0.005, 6)) @ p for p in poses[2:]])
    res = bundle_adjust(noisy, X + rng.normal(0, 0.02, X.shape), ci, pi, uv, K,
                        np.array([True, True, False, False, False]), huber_px=2.0, iterations=30, outlier_px=4.0)
    assert not res.inlier[bad].any()
    assert res.inlier[np.setdiff1d(np.arange(len(uv)), bad)].mean() > 0.99
    assert np.abs(res.poses - poses).max() < 5e-3  # the robust loss kept the outliers from pulling the poses


def _observed(rng, poses, X, noise_px: float = 0.2):
    """Every point seen by every camera (through the true K), with pixel noise -> (cam_idx, pt_idx, uv)."""
    uv = np.concatenate([project(T, X, K)[0] for T in poses]) + rng.normal(0, noise_px, (len(poses) * len(X), 2))
    return np.repeat(np.arange(len(poses)), len(X)), np.tile(np.arange(len(X)), len(poses)), uv


def test_bundle_adjust_refines_the_focal_length(rng):
    """An uncalibrated camera's focal estimate 10 % off (330 px for 300): with the focal length free under a loose
    prior the adjustment recovers it with the poses; a tight prior holds it where the estimate was."""
    X = np.stack([rng.uniform(-2, 2, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(3, 6, 200)], 1)
    poses = np.stack([make_pose(so3_exp(np.array([0.02 * i, -0.08 * i, 0.03 * i])), [-0.1 * i, 0.03 * i, 0.0])
                      for i in range(6)])
    ci, pi, uv = _observed(rng, poses, X)
    K_guess = K.copy()
    K_guess[0, 0] = K_guess[1, 1] = 330.0
    fixed = np.array([True, True, False, False, False, False])
    noisy = poses.copy()
    noisy[2:] = np.stack([se3_exp(rng.normal(0, 0.005, 6)) @ p for p in poses[2:]])
    res = bundle_adjust(noisy, X + rng.normal(0, 0.05, X.shape), ci, pi, uv, K_guess, fixed, iterations=40,
                        focal_prior=(330.0, 100.0))
    assert res.K is not None and abs(res.K[0, 0] / 300.0 - 1) < 0.005
    assert res.K[1, 1] == res.K[0, 0] and res.K[0, 2] == K[0, 2]  # square pixels kept, principal point held
    assert 0 < res.focal_std < 3.0
    assert np.abs(res.poses - poses).max() < 5e-3
    held = bundle_adjust(noisy, X, ci, pi, uv, K_guess, fixed, iterations=40, focal_prior=(330.0, 0.01))
    assert abs(held.K[0, 0] - 330.0) < 0.1
    assert bundle_adjust(noisy, X, ci, pi, uv, K_guess, fixed, iterations=5).K is None  # the default: K as given


def test_bundle_adjust_refines_the_principal_point_with_the_focal_length(rng):
    """With ``principal_prior`` the principal point is free too: a guess 8 px off in each direction (and the focal
    length 5 % off) comes back to the truth from cameras that turn about all three axes."""
    X = np.stack([rng.uniform(-2, 2, 300), rng.uniform(-1.5, 1.5, 300), rng.uniform(3, 6, 300)], 1)
    poses = np.stack([make_pose(so3_exp(np.array([0.06 * np.sin(i), -0.08 * i, 0.05 * np.cos(i)])),
                                [-0.1 * i, 0.03 * i, 0.01 * i]) for i in range(8)])
    ci, pi, uv = _observed(rng, poses, X)
    K_guess = K.copy()
    K_guess[0, 0] = K_guess[1, 1] = 315.0
    K_guess[0, 2], K_guess[1, 2] = 168.0, 112.0
    fixed = np.zeros(len(poses), bool)
    fixed[0] = True
    res = bundle_adjust(poses, X, ci, pi, uv, K_guess, fixed, iterations=60, focal_prior=(315.0, 30.0),
                        principal_prior=(168.0, 112.0, 20.0))
    np.testing.assert_allclose(res.K[:2, 2], K[:2, 2], atol=1.0)
    assert abs(res.K[0, 0] / 300.0 - 1) < 0.005
    held = bundle_adjust(poses, X, ci, pi, uv, K_guess, fixed, iterations=60, focal_prior=(315.0, 30.0))
    np.testing.assert_array_equal(held.K[:2, 2], K_guess[:2, 2])  # without the prior it is held
