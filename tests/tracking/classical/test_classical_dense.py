"""Plane-sweep stereo on hand-made views of a textured plane at a known depth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from omgs_engine.lie import make_pose
from omgs_engine.tracking.classical.dense import lr_consistent, plane_homography, plane_sweep_depth, sweep_costs
from omgs_engine.tracking.classical.geometry import project
from omgs_engine.tracking.classical.pointmap import build_pointmap, dense_depth, unproject_depth

K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])


def _texture(rng, h=120, w=160):
    t = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.2)
    return cv2.normalize(t, None, 20, 235, cv2.NORM_MINMAX).astype(np.uint8)


def _pair(rng, depth=3.0, baseline=0.25):
    ref = _texture(rng)
    ref[40:80, 60:100] = 128  # a textureless patch: no reliable depth there
    T_sr = make_pose(np.eye(3), [-baseline, 0.0, 0.0])  # source camera 0.25 m to the right
    H = plane_homography(K, T_sr, depth)
    src = cv2.warpPerspective(ref, H, (160, 120), flags=cv2.INTER_LINEAR)
    return ref, src, T_sr


def test_plane_homography_matches_projection():
    T_sr = make_pose(cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0], [0.3, -0.1, 0.05])
    X = np.array([[0.4, -0.2, 2.5], [-0.7, 0.3, 2.5]])  # on the plane z = 2.5 of the reference
    uv_r, _ = project(np.eye(4), X, K)
    uv_s, _ = project(T_sr, X, K)
    x = np.c_[uv_r, np.ones(2)] @ plane_homography(K, T_sr, 2.5).T
    np.testing.assert_allclose(x[:, :2] / x[:, 2:], uv_s, atol=1e-9)


def test_plane_sweep_recovers_plane_depth(rng):
    ref, src, T_sr = _pair(rng)
    depth, conf = plane_sweep_depth(ref, [(src, T_sr)], K, 1.5, 6.0)
    valid = conf > 0
    assert valid.mean() > 0.4  # most of the overlap gets a depth
    assert np.median(np.abs(depth[valid] - 3.0) / 3.0) < 0.01
    assert np.percentile(np.abs(depth[valid] - 3.0) / 3.0, 95) < 0.05
    assert not valid[45:75, 65:95].any()  # the textureless patch is refused
    assert (depth[~valid] == 0).all() and (conf[valid] <= 1).all()


def test_plane_sweep_refuses_zero_baseline(rng):
    ref = _texture(rng)
    _, conf = plane_sweep_depth(ref, [(ref.copy(), np.eye(4))], K, 1.5, 6.0)
    assert not (conf > 0).any()  # no parallax: no measurable depth anywhere


def test_plane_sweep_bad_input():
    with pytest.raises(ValueError):
        plane_sweep_depth(np.zeros((8, 8), np.uint8), [], K, 1.0, 2.0)
    with pytest.raises(ValueError):
        plane_sweep_depth(np.zeros((8, 8), np.uint8), [(np.zeros((8, 8), np.uint8), np.eye(4))], K, 2.0, 1.0)


def test_left_right_check_known_answer():
    T_sr = make_pose(np.eye(3), [-0.2, 0, 0])
    d = np.full((120, 160), 3.0, np.float32)
    assert lr_consistent(d, d, K, T_sr, 0.01)[60, 80]  # both views agree on the plane
    assert not lr_consistent(d, d * 1.2, K, T_sr, 0.01)[60, 80]


def test_pointmap_sparse_overrides_dense():
    depth = np.full((4, 5), 2.0, np.float32)
    depth[0, 0] = 0
    conf = np.full((4, 5), 0.4, np.float32)
    pts, c = build_pointmap(depth, conf, np.array([[2.0, 1.0]]), np.array([3.0]), K)
    assert c[1, 2] == 1.0 and pts[1, 2, 2] == 3.0
    assert c[0, 0] == 0 and c[3, 4] == pytest.approx(0.4)
    np.testing.assert_allclose(unproject_depth(np.full((1, 1), 2.0, np.float32), np.eye(3))[0, 0], [0, 0, 2])


def test_between_planes_hook_runs_before_every_plane_and_changes_nothing(rng):
    ref, src, T_sr = _pair(rng)
    depths = 1.0 / np.linspace(1 / 6.0, 1 / 1.5, 12)
    calls = []
    plain = sweep_costs(ref.astype(np.float32), [(src.astype(np.float32), T_sr)], K, depths, 7)
    hooked = sweep_costs(ref.astype(np.float32), [(src.astype(np.float32), T_sr)], K, depths, 7,
                         lambda: calls.append(1))
    assert len(calls) == len(depths)
    for a, b in zip(plain, hooked):
        np.testing.assert_array_equal(a, b)


def test_dense_depth_sweeps_at_most_max_side(rng, monkeypatch):
    """A 640x480 keyframe with downscale 2 and max_side 160 sweeps at 160x120 and answers at 640x480."""
    import omgs_engine.tracking.classical.pointmap as pm

    seen = []
    real = pm.plane_sweep_depth

    def spy(ref, sources, Ks, *args, **kwargs):
        seen.append((ref.shape, Ks[0, 0]))
        return real(ref, sources, Ks, *args, **kwargs)

    monkeypatch.setattr(pm, "plane_sweep_depth", spy)
    ref, src, T_sr = _pair(rng)
    big = lambda g: cv2.resize(g, (640, 480), interpolation=cv2.INTER_CUBIC)
    K4 = K.copy()
    K4[:2] *= 4.0
    sparse = np.full(50, 3.0)
    depth, conf = dense_depth(big(ref), [(big(src), T_sr)], K4, sparse, 2, 24, max_side=160)
    assert seen[-1][0] == (120, 160) and seen[-1][1] == pytest.approx(K4[0, 0] / 4)
    assert depth.shape == (480, 640) and conf.shape == (480, 640)
    valid = conf > 0
    assert valid.mean() > 0.3 and np.median(np.abs(depth[valid] - 3.0) / 3.0) < 0.02
    dense_depth(big(ref), [(big(src), T_sr)], K4, sparse, 2, 24)  # no cap: 1/2 of the input
    assert seen[-1][0] == (240, 320)
