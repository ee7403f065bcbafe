import math

import numpy as np
import pytest
import torch

from omgs_engine import lie
from omgs_engine.camera import Intrinsics


def test_intrinsics_validation():
    for bad in [dict(fx=0), dict(fy=-1), dict(cx=math.nan), dict(width=0)]:
        kw = dict(fx=500.0, fy=500.0, cx=160.0, cy=120.0, width=320, height=240) | bad
        with pytest.raises(ValueError):
            Intrinsics(**kw)


def test_intrinsics_scaling_keeps_pixel_centres():
    K = Intrinsics(500.0, 400.0, 159.5, 119.5, 320, 240)
    h = K.scaled(160, 120)
    assert (h.fx, h.fy, h.cx, h.cy) == (250.0, 200.0, 79.5, 59.5)
    assert K.fit_long_side(640).width == 640 and K.fit_long_side(640).height == 480
    assert Intrinsics.from_dict(K.to_dict()) == K


def test_quaternion_roundtrip(rng):
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        R = lie.quat_wxyz_to_rotmat(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(lie.rotmat_to_quat_wxyz(R), q, atol=1e-10)
        Rt = lie.quat_wxyz_to_rotmat_t(torch.tensor(q))
        np.testing.assert_allclose(Rt.numpy(), R, atol=1e-12)
        np.testing.assert_allclose(lie.rotmat_to_quat_wxyz_t(torch.tensor(R)).numpy(), q, atol=1e-10)


def test_tum_pose_roundtrip(rng):
    R = lie.so3_exp(rng.normal(size=3))
    T = lie.make_pose(R, rng.normal(size=3))
    tum = lie.pose_to_tum(T)
    np.testing.assert_allclose(lie.pose_from_tum(tum[:3], tum[3:]), T, atol=1e-12)


def test_exp_log_and_inverse(rng):
    w = rng.normal(size=3) * 0.7
    np.testing.assert_allclose(lie.so3_log(lie.so3_exp(w)), w, atol=1e-10)
    xi = rng.normal(size=6)
    T = lie.se3_exp(xi)
    np.testing.assert_allclose(lie.se3_exp_t(torch.tensor(xi)).numpy(), T, atol=1e-12)
    S = lie.make_pose(lie.so3_exp(w), rng.normal(size=3), s=2.5)
    np.testing.assert_allclose(lie.inv_pose(S) @ S, np.eye(4), atol=1e-12)
    assert abs(lie.sim3_scale(S) - 2.5) < 1e-12
    assert lie.is_valid_pose(T) and not lie.is_valid_pose(np.full((4, 4), np.nan))


def test_sim3_exp_is_a_retraction():
    xi = torch.zeros(7, dtype=torch.float64, requires_grad=True)
    T = lie.sim3_exp_t(xi)
    assert torch.allclose(T, torch.eye(4, dtype=torch.float64))
    xi2 = torch.tensor([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, math.log(2.0)], dtype=torch.float64)
    T2 = lie.sim3_exp_t(xi2)
    assert abs(torch.linalg.det(T2[:3, :3]).item() - 8.0) < 1e-9


def test_se3_exp_batch_equals_row_by_row(rng):
    xi = rng.normal(size=(6, 6)) * 0.4
    xi[0, 3:] = 0.0  # pure translation
    xi[1, 3:] = 1e-10  # below the series threshold
    batch = lie.se3_exp_batch(xi)
    for x, T in zip(xi, batch):
        np.testing.assert_allclose(T, lie.se3_exp(x), atol=1e-15)
    np.testing.assert_allclose(batch[0, :3, 3], xi[0, :3], atol=0)  # no rotation: the translation is rho
    np.testing.assert_allclose(lie.se3_exp_t(torch.tensor(xi[2])).numpy(), batch[2], atol=1e-12)
