import numpy as np
import pytest
import torch

from omgs_engine.camera import Intrinsics
from omgs_engine.config import MappingConfig
from omgs_engine.lie import make_pose, so3_exp
from omgs_engine.mapping.losses import gaussian_window, isotropic_loss, psnr, rgb_loss, ssim
from omgs_engine.mapping.mapper import ExtraLoss, Mapper, MapView, mapping_view_id
from omgs_engine.tracking.base import Keyframe

INTR = Intrinsics(30.0, 30.0, 15.5, 11.5, 32, 24)


def plane_keyframe(kf_id, T_wc, seed=0, z=2.0):
    """A fronto-parallel textured plane at depth z seen by a 32x24 camera."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(32, dtype=np.float32), np.arange(24, dtype=np.float32))
    pts = np.stack([(u - INTR.cx) / INTR.fx * z, (v - INTR.cy) / INTR.fy * z, np.full_like(u, z)], -1)
    img = (np.stack([np.sin(u / 3) * 0.4 + 0.5, np.cos(v / 2) * 0.4 + 0.5, rng.random(u.shape) * 0.2 + 0.4], -1)
           * 255).astype(np.uint8)
    conf = np.ones((24, 32), np.float32)
    return Keyframe(kf_id, kf_id * 5, float(kf_id), img, INTR, T_wc, pts.astype(np.float32), conf)


def test_ssim_known_answers():
    a = torch.rand(20, 20, 3, generator=torch.Generator().manual_seed(0))
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-6)
    assert float(ssim(a, 1 - a)) < 0
    w = gaussian_window()
    assert w.shape == (11, 11) and float(w.sum()) == pytest.approx(1.0) and float(w[5, 5]) == float(w.max())
    # constant images: SSIM = (2 m1 m2 + C1) / (m1^2 + m2^2 + C1)
    x, y = torch.full((12, 12, 1), 0.2), torch.full((12, 12, 1), 0.6)
    assert float(ssim(x, y)) == pytest.approx((2 * 0.12 + 1e-4) / (0.04 + 0.36 + 1e-4), rel=1e-4)
    with pytest.raises(ValueError):
        ssim(torch.zeros(5, 5, 3), torch.zeros(5, 5, 3))


def test_rgb_loss_formula_and_gradient():
    a = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(1), requires_grad=True)
    b = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(2))
    l = rgb_loss(a, b, 0.2)
    ref = 0.8 * (a - b).abs().mean() + 0.2 * (1 - ssim(a, b))
    assert l.item() == pytest.approx(ref.item())
    l.backward()
    assert torch.isfinite(a.grad).all()
    assert psnr(b, b) == float("inf") and psnr(torch.zeros(2, 2), torch.full((2, 2), 0.1)) == pytest.approx(20.0)
    assert float(isotropic_loss(torch.tensor([[1.0, 1.0, 1.0], [1.0, 2.0, 3.0]]))) == pytest.approx((0 + 2 / 3) / 2)


def test_mapper_fits_a_plane():
    cfg = MappingConfig(map_resolution=32, iterations_per_keyframe=15, prune_screen_fraction=0.5)
    m = Mapper(cfg, feature_dim=0)
    T0 = np.eye(4)
    v0 = m.add_keyframe(plane_keyframe(0, T0))
    assert isinstance(v0, MapView) and v0.kind == "keyframe" and v0.image.shape == (24, 32, 3)
    assert len(m.gmap) == 24 * 32
    T1 = make_pose(np.eye(3), np.array([0.05, 0.0, 0.0]))
    before = m.render_view(v0, features=False).color.detach()
    st = m.optimize()
    assert st["iterations"] == 15 and st["gaussians"] == 24 * 32
    after = m.render_view(v0, features=False).color.detach()
    assert psnr(after, v0.image) > psnr(before, v0.image) + 1.0
    held = m.render_view(MapView(99, "keyframe", v0.image, T1, INTR), features=False)  # no exposure for unknown views
    assert held.color.shape == (24, 32, 3) and float(held.alpha.detach().mean()) > 0.5


def test_first_keyframe_fixes_the_colour_gauge_and_later_views_learn_their_exposure():
    cfg = MappingConfig(map_resolution=32, iterations_per_keyframe=60, prune_screen_fraction=0.5, lr_exposure=0.05)
    m = Mapper(cfg, feature_dim=0)
    m.add_keyframe(plane_keyframe(0, np.eye(4)))
    dark = plane_keyframe(1, np.eye(4))
    dark.image = (dark.image * 0.7).astype(np.uint8)  # the same plane seen with a shorter exposure
    m.add_keyframe(dark)
    assert 0 not in m.exposure and 1 in m.exposure  # no free global scale shared by the map and every view
    m.optimize()
    a = m.exposure[1][0].item()
    assert -0.6 < a < -0.1  # log 0.7 = -0.36: the darkening went into view 1's exposure, not into the map colours
    base = m.render_view(m.views[0], features=False).color.detach()
    assert psnr(base, m.views[0].image) > 25  # the map keeps keyframe 0's colours


def test_views_ids_window_and_update_pose_reanchors():
    cfg = MappingConfig(map_resolution=32, iterations_per_keyframe=2, window_keyframes=2, random_past_keyframes=1)
    m = Mapper(cfg, feature_dim=0)
    for k in range(4):
        m.add_keyframe(plane_keyframe(k, make_pose(np.eye(3), np.array([0.3 * k, 0, 0])), seed=k))
    mv = m.add_mapping_frame(12, plane_keyframe(9, np.eye(4)).image, np.eye(4), INTR)
    assert mv.id == mapping_view_id(12) == -13 and mv.kind == "mapping"
    win = {v.id for v in m._window()}
    assert {2, 3, -13} <= win and len(win) == 4  # 2 recent + 1 random past + the mapping frame
    ids = m.gmap.keyframe_ids
    before = m.gmap.means.detach()[ids == 1].clone()
    T_new = make_pose(so3_exp(np.array([0.0, 0.1, 0.0])), np.array([0.3, 0.1, 0.0]))
    m.update_pose(1, T_new)
    D = T_new @ np.linalg.inv(make_pose(np.eye(3), np.array([0.3, 0, 0])))
    after = m.gmap.means.detach()[m.gmap.keyframe_ids == 1].double().numpy()
    assert np.allclose(after, before.double().numpy() @ D[:3, :3].T + D[:3, 3], atol=1e-5)
    assert np.allclose(m.views[1].T_wc, T_new)
    with pytest.raises(KeyError):
        m.update_pose(77, np.eye(4))
    with pytest.raises(ValueError):
        m.update_pose(1, np.full((4, 4), np.nan))


class CountingLoss:
    name = "counting"
    lr = 0.1

    def __init__(self):
        self.w = torch.nn.Parameter(torch.tensor(1.0))
        self.calls = 0

    def parameters(self):
        return [self.w]

    def __call__(self, out, view, gmap):
        self.calls += 1
        assert out.feature is not None and out.feature.shape[-1] == gmap.feature_dim
        return (self.w - 3.0) ** 2 + 0.01 * out.feature.square().mean()


def test_extra_loss_is_optimised_without_the_mapper_knowing_it():
    m = Mapper(MappingConfig(map_resolution=32, iterations_per_keyframe=5, prune_screen_fraction=0.5),
               feature_dim=4)
    m.add_keyframe(plane_keyframe(0, np.eye(4)))
    loss = CountingLoss()
    assert isinstance(loss, ExtraLoss)
    m.add_loss(loss)
    m.optimize()
    assert loss.calls == 5 and loss.w.item() > 1.2  # moved toward 3 at lr 0.1


def test_state_dict_round_trip():
    m = Mapper(MappingConfig(map_resolution=32, iterations_per_keyframe=3, prune_screen_fraction=0.5), feature_dim=2)
    m.add_keyframe(plane_keyframe(0, np.eye(4)))
    m.add_mapping_frame(3, plane_keyframe(1, np.eye(4)).image, np.eye(4), INTR)
    m.optimize()
    st = m.state_dict()
    assert all(isinstance(t, torch.Tensor) for t in st["tensors"].values())
    import json

    json.dumps(st["meta"])
    m2 = Mapper(MappingConfig(map_resolution=32), feature_dim=2)
    m2.load_state_dict(st)
    assert set(m2.views) == set(m.views) and m2.keyframe_order == [0]
    a = m.render_view(m.views[0]).color
    b = m2.render_view(m2.views[0]).color
    assert torch.allclose(a, b, atol=1e-6)
    m2.optimize(2)  # training resumes


def test_keyframe_at_higher_resolution_is_downsampled_to_map_resolution():
    big = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    u, v = np.meshgrid(np.arange(64, dtype=np.float32), np.arange(48, dtype=np.float32))
    pts = np.stack([(u - 31.5) / 60 * 2, (v - 23.5) / 60 * 2, np.full_like(u, 2.0)], -1)
    kf = Keyframe(0, 0, 0.0, np.full((48, 64, 3), 128, np.uint8), big, np.eye(4), pts, np.ones((48, 64), np.float32))
    m = Mapper(MappingConfig(map_resolution=32), feature_dim=0)
    view = m.add_keyframe(kf)
    assert view.intrinsics.width == 32 and len(m.gmap) == 32 * 24
    # init_scale footprints at the map resolution: init_scale * distance / (f / 2), f / 2 = 30
    dist = np.linalg.norm(pts[::2, ::2].reshape(-1, 3), axis=1)
    assert torch.allclose(m.gmap.scales[:, 0].sort().values,
                          torch.tensor(np.sort(m.cfg.init_scale * dist / 30.0), dtype=torch.float32), rtol=1e-5)


def test_sim3_keyframe_scales_points_and_footprints():
    s = 2.0
    T = make_pose(np.eye(3), np.array([0.0, 0.0, 1.0]), s=s)
    m = Mapper(MappingConfig(map_resolution=32), feature_dim=0)
    kf = plane_keyframe(0, T)
    m.add_keyframe(kf)
    pw = kf.points.reshape(-1, 3).astype(np.float64) * s + [0, 0, 1]
    assert np.allclose(np.sort(m.gmap.means.detach().numpy()[:, 2]), np.sort(pw[:, 2]), atol=1e-5)
    # footprint in world units: init_scale * world distance / focal
    dist = np.linalg.norm(pw - [0, 0, 1], axis=1)
    assert np.allclose(np.sort(m.gmap.scales.detach().numpy()[:, 0]), np.sort(m.cfg.init_scale * dist / INTR.fx),
                       rtol=1e-5)


def test_schedules_count_iterations_across_optimize_calls(monkeypatch):
    from omgs_engine.config import DensifyConfig

    cfg = MappingConfig(map_resolution=32, prune_interval=3, prune_screen_fraction=0.5,
                        densify=DensifyConfig(enabled=True, interval=2))
    m = Mapper(cfg, feature_dim=0)
    m.add_keyframe(plane_keyframe(0, np.eye(4)))
    calls = {"densify": 0, "prune": 0}
    real_step, real_prune = m.density.step, m.prune

    def step(*a, **k):
        calls["densify"] += 1
        return real_step(*a, **k)

    def prune():
        calls["prune"] += 1
        return real_prune()

    monkeypatch.setattr(m.density, "step", step)
    monkeypatch.setattr(m, "prune", prune)
    for _ in range(6):
        m.optimize(1)  # as the system does
    assert m.iteration == 6 and calls == {"densify": 3, "prune": 2}
    with torch.no_grad():
        m.gmap.logit_opacities[:10] = -20.0  # transparent: removed by the final refinement's prune
    n = len(m.gmap)
    m.final_refine(1)
    assert len(m.gmap) <= n - 10


def test_while_streaming_only_the_recent_keyframes_gaussians_are_densified(monkeypatch):
    """``densify.recent_only``: the mapping window's recent keyframes' Gaussians are eligible for clone / split while
    frames stream, every Gaussian in the final refinement; off, every Gaussian always."""
    from omgs_engine.config import DensifyConfig

    cfg = MappingConfig(map_resolution=32, window_keyframes=2, densify=DensifyConfig(enabled=True, interval=1))
    m = Mapper(cfg, feature_dim=0)
    for i in range(4):
        m.add_keyframe(plane_keyframe(i, _offset(0.05 * i)))
    seen = []
    real_step = m.density.step

    def step(gmap, *a, **k):
        seen.append(a[2] if len(a) > 2 else k.get("eligible"))
        owners.append(gmap.keyframe_ids.clone())
        return real_step(gmap, *a, **k)

    owners: list = []
    monkeypatch.setattr(m.density, "step", step)
    m.optimize(1)
    eligible, kf_of = seen[-1], owners[-1]
    assert eligible is not None and eligible.any() and len(eligible) == len(kf_of)
    assert set(kf_of[eligible].tolist()) <= set(m.keyframe_order[-2:])
    assert not eligible[torch.isin(kf_of, torch.tensor(m.keyframe_order[:2]))].any()
    m.final_refine(1)
    assert seen[-1] is None  # the final refinement densifies every keyframe's Gaussians
    m.cfg = cfg.model_copy(update={"densify": DensifyConfig(enabled=True, interval=1, recent_only=False)})
    m.optimize(1)
    assert seen[-1] is None


def _offset(dx: float, dy: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (dx, dy, 0.0)
    return T


def test_a_keyframe_seeds_only_where_the_map_does_not_explain_its_view():
    def added(cfg, second):
        m = Mapper(cfg, feature_dim=0)
        m.add_keyframe(plane_keyframe(0, np.eye(4)))
        n0 = len(m.gmap)
        m.add_keyframe(second)
        return n0, len(m.gmap) - n0, m.seeding

    def noisy(kf, sigma=0.05):  # depth noise as a real pointmap has (2.5 % of the depth, inside seed_depth_margin)
        z = 1.0 + np.random.default_rng(7).normal(0.0, sigma / 2.0, kf.points.shape[:2]).astype(np.float32)
        return Keyframe(kf.id, kf.frame_index, kf.timestamp, kf.image, kf.intrinsics, kf.T_wc,
                        (kf.points * z[..., None]).astype(np.float32), kf.confidence)

    cfg = MappingConfig(map_resolution=32)
    # the same wall seen from 10 cm to the side (the view shifts by 1.5 px): only the newly seen strip is unexplained
    n0, new, seeding = added(cfg, noisy(plane_keyframe(1, _offset(0.1), seed=1)))
    assert n0 == 32 * 24 and new <= 0.15 * n0, (n0, new)
    assert seeding["explained"] >= 0.8 * n0 and seeding["candidates"] == n0
    assert seeding["seeded"] == new and seeding["keyframe"] == 1
    # without the test every keyframe seeds wherever it sees (up to the voxel de-duplication)
    _, new_all, _ = added(cfg.model_copy(update={"seed_unexplained": False}),
                          noisy(plane_keyframe(1, _offset(0.1), seed=1)))
    assert new_all >= 0.5 * n0, new_all
    # a surface in front of the map (a plane at half the depth) is new wherever it is seen
    _, new_front, _ = added(cfg, plane_keyframe(1, np.eye(4), seed=1, z=1.0))
    assert new_front >= 0.95 * n0, new_front


def test_map_budget_drops_the_least_opaque_gaussians_but_never_the_new_keyframes():
    cap = 1000
    m = Mapper(MappingConfig(map_resolution=32, max_gaussians=cap, seed_unexplained=False), feature_dim=0)
    m.add_keyframe(plane_keyframe(0, np.eye(4)))
    with torch.no_grad():
        m.gmap.logit_opacities[:100] = -5.0  # the faintest: these go first
    faint = m.gmap.means[:100].clone()
    for k, dx in enumerate((3.0, 6.0), start=1):  # side by side walls: nothing de-duplicated
        m.add_keyframe(plane_keyframe(k, _offset(dx), seed=k))
        assert len(m.gmap) <= cap
        assert int((m.gmap.keyframe_ids == k).sum()) == 32 * 24  # the new keyframe is whole
    assert m.budget_pruned == 3 * 32 * 24 - len(m.gmap)
    growth = m.growth()
    assert growth["max_gaussians"] == cap and growth["budget_pruned"] == m.budget_pruned
    assert growth["seeded"] == 3 * 32 * 24 and growth["last_keyframe"]["seeded"] == 32 * 24
    m2 = Mapper(MappingConfig(map_resolution=32, max_gaussians=cap), feature_dim=0)
    m2.load_state_dict(m.state_dict())  # a restored map keeps its counters
    assert m2.growth() == growth
    kept = m.gmap.means
    assert not any(bool((kept == p).all(dim=1).any()) for p in faint)


def test_register_recovers_a_perturbed_pose_against_the_map():
    m = Mapper(MappingConfig(map_resolution=32), feature_dim=0)
    kf = plane_keyframe(0, np.eye(4))
    m.add_keyframe(kf)
    wrong = make_pose(so3_exp(np.array([0.0, 0.05, 0.0])), np.array([0.0, -0.1, 0.0]))  # 2.2 px off
    T, info = m.register(kf.image, wrong, INTR, iterations=60, lr=0.005)
    X = kf.points.reshape(-1, 3).astype(np.float64)  # the wall, in the world (the keyframe is at the origin)

    def err(T_wc):  # mean pixel displacement of the wall in the view (a plane cannot tell some motions apart)
        Xc = (X - T_wc[:3, 3]) @ T_wc[:3, :3]
        uv = np.stack([INTR.fx * Xc[:, 0] / Xc[:, 2] + INTR.cx, INTR.fy * Xc[:, 1] / Xc[:, 2] + INTR.cy], 1)
        uv0 = np.stack([INTR.fx * X[:, 0] / X[:, 2] + INTR.cx, INTR.fy * X[:, 1] / X[:, 2] + INTR.cy], 1)
        return float(np.linalg.norm(uv - uv0, axis=1).mean())

    assert info["loss_end"] < info["loss_start"]
    # what is left (0.65 px) is the planar scene's own bias: Gaussians at one depth composite in index order
    assert err(wrong) > 2.0 and err(T) < 0.4 * err(wrong), (err(T), err(wrong))
    assert len(m.views) == 1 and m.iteration == 0  # the map and its views are untouched


def test_colour_test_seeds_where_detail_is_wrong_but_not_for_an_exposure_change():
    cfg = MappingConfig(map_resolution=32, seed_color_error=0.08)
    base = plane_keyframe(0, np.eye(4))

    def added(image):
        m = Mapper(cfg, feature_dim=0)
        m.add_keyframe(base)
        n0 = len(m.gmap)
        second = plane_keyframe(1, _offset(0.004))  # 0.06 px: the same view, noisy enough to dodge the voxel test
        m.add_keyframe(Keyframe(1, 5, 1.0, image, INTR, second.T_wc, second.points * 1.01, second.confidence))
        return (len(m.gmap) - n0) / n0

    darker = (base.image.astype(np.float32) * 0.7 + 10).astype(np.uint8)  # the camera's exposure changed
    assert added(darker) < 0.05
    changed = base.image.copy()
    changed[:, :16] = 255 - changed[:, :16]  # the left half shows something else
    assert 0.4 < added(changed) < 0.8  # the left half, and a little where the render blurs the noisy texture
    cfg = cfg.model_copy(update={"seed_color_error": 0.0})  # geometry alone: nothing new to seed
    assert added(changed) < 0.05
