import math

import numpy as np
import pytest
import torch

from omgs_engine.camera import Intrinsics
from omgs_engine.config import DensifyConfig, MappingConfig
from omgs_engine.lie import make_pose, so3_exp
from omgs_engine.mapping.densify import DensityControl
from omgs_engine.mapping.gaussians import GaussianMap, _quat_mul
from omgs_engine.mapping.render import quat_to_rotmat


def grid_points(n=10, z=2.0, spacing=0.02):
    u, v = np.meshgrid(np.arange(n), np.arange(n))
    return np.stack([u.ravel() * spacing, v.ravel() * spacing, np.full(n * n, z)], 1)


def test_add_from_pointmap_threshold_scale_and_dedup():
    g = GaussianMap(feature_dim=4)
    pts = grid_points()
    conf = np.linspace(0, 1, 100)
    added = g.add_from_pointmap(pts, np.full((100, 3), 0.5), conf, 3, cam_center=np.zeros(3), focal=100.0,
                                conf_threshold=0.5)
    assert added == int((conf > 0.5).sum()) == len(g)
    # initial scale = pixel footprint = distance / focal, isotropic; identity rotation; opacity 0.5
    d = np.linalg.norm(pts[conf > 0.5], axis=1)
    assert torch.allclose(g.scales, torch.tensor(d / 100.0, dtype=torch.float32)[:, None].expand(-1, 3), rtol=1e-5)
    assert torch.allclose(g.opacities, torch.full((added,), 0.5))
    assert bool((g.keyframe_ids == 3).all()) and g.features.shape == (added, 4)
    # the same points again: those already in the map fall into occupied voxels, only the others are added
    pts = pts + 0.005  # off the voxel boundaries
    g.means.data += 0.005
    assert g.add_from_pointmap(pts, np.full((100, 3), 0.5), np.ones(100), 4, cam_center=np.zeros(3), focal=100.0,
                               voxel_size=0.02) == 100 - added
    assert g.add_from_pointmap(pts + [5, 0, 0], np.full((100, 3), 0.5), np.ones(100), 4, cam_center=np.zeros(3),
                               focal=100.0, voxel_size=0.02) == 100


def test_add_rejects_bad_input():
    g = GaussianMap()
    with pytest.raises(ValueError):
        g.add_from_pointmap(np.zeros((3, 2)), np.zeros((3, 3)), np.ones(3), 0, cam_center=np.zeros(3), focal=1.0)
    with pytest.raises(ValueError):
        g.add_from_pointmap(np.zeros((3, 3)), np.zeros((3, 3)), np.ones(3), 0, cam_center=np.zeros(3), focal=-1.0)
    pts = grid_points(2)
    pts[0, 0] = np.nan
    assert g.add_from_pointmap(pts, np.zeros((4, 3)), np.ones(4), 0, cam_center=np.zeros(3), focal=100.0) == 3


def test_reanchor_rigid_and_sim3():
    g = GaussianMap(feature_dim=0)
    g.add_from_pointmap(grid_points(3), np.zeros((9, 3)), np.ones(9), 1, cam_center=np.zeros(3), focal=50.0)
    g.add_from_pointmap(grid_points(3) + 3, np.zeros((9, 3)), np.ones(9), 2, cam_center=np.zeros(3), focal=50.0)
    before = g.means.detach().clone()
    q0 = g.quats.detach().clone()
    s0 = g.log_scales.detach().clone()
    T_old = make_pose(so3_exp(np.array([0.1, 0.2, -0.1])), np.array([0.5, 0.0, 1.0]))
    R = so3_exp(np.array([0.0, 0.3, 0.1]))
    T_new = make_pose(R, np.array([0.1, -0.2, 0.3]), s=2.0) @ T_old
    assert g.reanchor_keyframe(1, T_old, T_new) == 9
    D = T_new @ np.linalg.inv(T_old)
    mine = g.means.detach()[g.keyframe_ids == 1].double().numpy()
    ref = before[:9].double().numpy() @ D[:3, :3].T + D[:3, 3]
    assert np.allclose(mine, ref, atol=1e-5)
    assert torch.equal(g.means.detach()[9:], before[9:])  # other keyframe untouched
    assert torch.allclose(g.log_scales.detach()[:9], s0[:9] + math.log(2.0), atol=1e-6)
    Rg = quat_to_rotmat(g.quats.detach()[:9]).double().numpy()
    assert np.allclose(Rg, np.broadcast_to(R, Rg.shape) @ quat_to_rotmat(q0[:9]).double().numpy(), atol=1e-5)


def test_quaternion_product_composes_rotations():
    a, b = torch.randn(5, 4), torch.randn(5, 4)
    a, b = a / a.norm(dim=1, keepdim=True), b / b.norm(dim=1, keepdim=True)
    assert torch.allclose(quat_to_rotmat(_quat_mul(a, b)), quat_to_rotmat(a) @ quat_to_rotmat(b), atol=1e-5)


def test_prune_carries_adam_state_and_append_adds_zero_moments():
    g = GaussianMap(feature_dim=2)
    g.add_from_pointmap(grid_points(4), np.full((16, 3), 0.3), np.ones(16), 0, cam_center=np.zeros(3), focal=80.0)
    cfg = MappingConfig()
    opt = torch.optim.Adam(g.optimizer_param_groups(cfg))
    assert {grp["name"] for grp in opt.param_groups} == {"means", "quats", "log_scales", "logit_opacities",
                                                          "colors", "features"}
    assert opt.param_groups[0]["lr"] == pytest.approx(cfg.lr_means * g.spatial_scale)
    (g.means.sum() + g.colors.sum() * 2).backward()
    opt.step()
    m_before = opt.state[g.colors]["exp_avg"].clone()
    keep = torch.arange(16) % 2 == 0
    assert g.prune(keep, opt) == 8 and len(g) == 8
    assert torch.equal(opt.state[g.colors]["exp_avg"], m_before[keep])
    assert opt.param_groups[4]["params"][0] is g.colors
    g.add_from_pointmap(grid_points(2) + 4, np.zeros((4, 3)), np.ones(4), 1, cam_center=np.zeros(3), focal=80.0,
                        optimizer=opt)
    assert opt.state[g.colors]["exp_avg"].shape == (12, 3)
    assert float(opt.state[g.colors]["exp_avg"][8:].abs().sum()) == 0
    g.colors.sum().backward()
    opt.step()  # the optimizer still works on the new tensors


def test_save_load_renders_identically(tmp_path):
    g = GaussianMap(feature_dim=3)
    g.add_from_pointmap(grid_points(6, spacing=0.05), np.random.default_rng(0).random((36, 3)), np.ones(36), 5,
                        cam_center=np.zeros(3), focal=60.0)
    with torch.no_grad():
        g.features.normal_()
    g.save(tmp_path / "map")
    h = GaussianMap.load(tmp_path / "map")
    intr = Intrinsics(60.0, 60.0, 15.5, 11.5, 32, 24)
    T = make_pose(np.eye(3), np.array([0.1, 0.1, 0.0]))
    a, b = g.render(T, intr), h.render(T, intr)
    assert torch.equal(a.color, b.color) and torch.equal(a.feature, b.feature) and torch.equal(a.depth, b.depth)
    assert torch.equal(h.keyframe_ids, g.keyframe_ids) and h.spatial_scale == g.spatial_scale
    assert not any(p.suffix == ".pkl" for p in (tmp_path / "map").iterdir())


def test_snapshot_is_detached_copy():
    g = GaussianMap(feature_dim=1)
    g.add_from_pointmap(grid_points(2), np.zeros((4, 3)), np.ones(4), 0, cam_center=np.zeros(3), focal=10.0)
    s = g.snapshot()
    with torch.no_grad():
        g.means.add_(1.0)
    assert not s.means.requires_grad and float((g.means.detach() - s.means).abs().min()) == pytest.approx(1.0)


def test_render_pose_gradient_through_T_wc_matches_finite_differences():
    """The pose gradient (what tracking descends) against central differences: torch.autograd.gradcheck in float64
    on a 16-Gaussian map at 16 x 12, for a colour + depth loss, with respect to the 16 entries of T_wc and to an
    se(3) twist applied to it (eps 1e-6, atol 1e-5, rtol 1e-4); the float32 map gives the same gradient to 1e-3."""
    from omgs_engine.lie import se3_exp_t
    from omgs_engine.mapping.gaussians import PARAM_NAMES

    g = GaussianMap(feature_dim=0)
    g.add_from_pointmap(grid_points(4, spacing=0.1) - [0.15, 0.15, 0.0], np.random.default_rng(1).random((16, 3)),
                        np.ones(16), 0, cam_center=np.zeros(3), focal=20.0)
    g32 = g.snapshot()
    for name in PARAM_NAMES:
        getattr(g, name).data = getattr(g, name).data.double()
    intr = Intrinsics(20.0, 20.0, 7.5, 5.5, 16, 12)
    T0 = torch.as_tensor(make_pose(so3_exp(np.array([0.02, -0.03, 0.01])), np.array([0.01, 0.02, -0.05])),
                         dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    w_rgb = torch.rand(12, 16, 3, generator=gen, dtype=torch.float64)
    w_d = torch.rand(12, 16, generator=gen, dtype=torch.float64)

    def loss(T, m=g):
        out = m.render(T, intr, features=False)
        assert int((out.radii > 0).sum()) == 16  # every Gaussian on screen: the gradient sees all of them
        return (out.color * w_rgb.to(out.color)).sum() + (out.depth * w_d.to(out.depth)).sum()

    T = T0.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(loss, (T,), eps=1e-6, atol=1e-5, rtol=1e-4)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: loss(se3_exp_t(x) @ T0), (xi,), eps=1e-6, atol=1e-5, rtol=1e-4)

    (grad64,) = torch.autograd.grad(loss(T), T)
    T32 = T0.float().requires_grad_(True)
    (grad32,) = torch.autograd.grad(loss(T32, g32), T32)
    assert float(grad64.abs().max()) > 1.0  # a gradient worth checking
    assert torch.allclose(grad32.double(), grad64, rtol=1e-3, atol=1e-3 * float(grad64.abs().max()))


def test_density_control_clones_small_splits_large_prunes_transparent():
    g = GaussianMap(feature_dim=0)
    g.add_from_pointmap(grid_points(2), np.zeros((4, 3)), np.ones(4), 0, cam_center=np.zeros(3), focal=100.0)
    g.spatial_scale = 1.0
    with torch.no_grad():
        g.log_scales[1] = math.log(0.5)  # large: split
        g.logit_opacities[3] = -10.0  # transparent: pruned
    dc = DensityControl(DensifyConfig(grad_threshold=0.01, percent_dense=0.05))
    dc.reset(4, "cpu")
    dc.grad_sum[:] = torch.tensor([1.0, 1.0, 0.0, 0.0])
    dc.count[:] = 1
    st = dc.step(g, prune_opacity=0.005)
    assert st == {"cloned": 1, "split": 1, "pruned": 1}
    # 4 - 1 split original - 1 pruned + 1 clone + 2 split children
    assert len(g) == 5
    assert int((g.log_scales.detach()[:, 0] - math.log(0.5 / 1.6)).abs().lt(1e-5).sum()) == 2


def test_density_control_touches_only_the_eligible_gaussians():
    """``eligible`` (the recent keyframes' Gaussians while frames stream): a hot Gaussian outside it is neither
    cloned nor split."""
    g = GaussianMap(feature_dim=0)
    g.add_from_pointmap(grid_points(2), np.zeros((4, 3)), np.ones(4), 0, cam_center=np.zeros(3), focal=100.0)
    g.spatial_scale = 1.0
    dc = DensityControl(DensifyConfig(grad_threshold=0.01, percent_dense=0.05))
    dc.reset(4, "cpu")
    dc.grad_sum[:] = 1.0  # all four hot, all small: all would be cloned
    dc.count[:] = 1
    st = dc.step(g, prune_opacity=0.005, eligible=torch.tensor([True, False, True, False]))
    assert st == {"cloned": 2, "split": 0, "pruned": 0} and len(g) == 6
