"""The pure-PyTorch splatter against the brute-force oracle, gradcheck, degenerate input, the gsplat parity (CUDA)."""

from __future__ import annotations

import math

import pytest
import torch
from oracle import brute_force_render

from omgs_engine.mapping.render import RenderOutput, gsplat_K, render
from omgs_engine.mapping.render.pairs import build_pairs
from omgs_engine.mapping.render.projection import project_gaussians


def random_scene(n, seed=0, dtype=torch.float32, d=4, opacity=(0.05, 0.95)):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([1.0, 0.8, 0.6], dtype=dtype)
    means[:, 2] += 4.0
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.exp(torch.randn(n, 3, generator=g, dtype=dtype) * 0.5 - 3.0)
    op = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(n, generator=g, dtype=dtype)
    col = torch.rand(n, 3, generator=g, dtype=dtype)
    feat = torch.randn(n, d, generator=g, dtype=dtype) if d else None
    return [means, quats, scales, op, col, feat]


def camera(width=64, height=48, f=60.0, dtype=torch.float32):
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=dtype)
    vm = torch.eye(4, dtype=dtype)
    vm[:3, 3] = torch.tensor([0.1, -0.05, 0.2], dtype=dtype)
    c, s = math.cos(0.1), math.sin(0.1)
    vm[:3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=dtype)
    return vm, K


@pytest.mark.parametrize("seed,n,size", [(0, 300, (64, 48)), (1, 800, (50, 37)), (2, 60, (33, 70))])
def test_matches_brute_force_oracle(seed, n, size):
    w, h = size
    scene = random_scene(n, seed)
    vm, K = camera(w, h)
    bg = torch.tensor([0.1, 0.5, 0.9])
    out = render(*scene, vm, K, w, h, background=bg)
    c, f, d, a = brute_force_render(*scene, vm, K, w, h, background=bg)
    assert out.color.shape == (h, w, 3) and out.feature.shape == (h, w, 4) and out.depth.shape == (h, w)
    assert float(a.max()) > 0.5  # the scene is not empty
    for mine, ref in [(out.color, c), (out.feature, f), (out.alpha, a)]:
        assert torch.allclose(mine, ref, atol=1e-5, rtol=0)
    assert torch.allclose(out.depth, d, atol=1e-5 * float(d.abs().max()), rtol=0)


def test_opaque_scene_terminates_early_like_the_oracle():
    # many opaque overlapping Gaussians: transmittance reaches 1e-4 and the later ones must be skipped
    scene = random_scene(1500, seed=3, opacity=(0.9, 0.9999))
    scene[2] = scene[2] * 3
    vm, K = camera(32, 32)
    out = render(*scene, vm, K, 32, 32)
    c, f, d, a = brute_force_render(*scene, vm, K, 32, 32)
    assert float(a.max()) > 0.999
    assert torch.allclose(out.color, c, atol=1e-5) and torch.allclose(out.alpha, a, atol=1e-5)
    assert torch.allclose(out.feature, f, atol=1e-5) and torch.allclose(out.depth, d, atol=1e-5 * float(d.abs().max()))


def test_gradients_match_oracle_autograd_in_double():
    dt = torch.float64
    scene = random_scene(150, seed=4, dtype=dt)
    vm, K = camera(40, 30, 40.0, dt)
    params = [t.requires_grad_(True) for t in scene] + [vm.requires_grad_(True)]
    g = torch.Generator().manual_seed(9)
    wts = [torch.randn(30, 40, 3, generator=g, dtype=dt), torch.randn(30, 40, 4, generator=g, dtype=dt),
           torch.randn(30, 40, generator=g, dtype=dt), torch.randn(30, 40, generator=g, dtype=dt)]
    bg = torch.tensor([0.2, 0.3, 0.4], dtype=dt)

    def loss(outs):
        return sum((o * w).sum() for o, w in zip(outs, wts))

    o = render(*scene, vm, K, 40, 30, background=bg)
    mine = torch.autograd.grad(loss([o.color, o.feature, o.depth, o.alpha]), params)
    ref = torch.autograd.grad(loss(brute_force_render(*scene, vm, K, 40, 30, background=bg)), params)
    for name, a, b in zip(["means", "quats", "scales", "opacities", "colors", "features", "viewmat"], mine, ref):
        assert torch.allclose(a, b, atol=1e-9 * float(b.abs().max()) + 1e-12), name


def test_gradients_match_oracle_with_opaque_gaussians_and_early_termination():
    # alphas clamped at 0.999 (no gradient through them) and pixels that terminate: both against the oracle's autograd
    dt = torch.float64
    scene = random_scene(300, seed=12, dtype=dt, opacity=(0.9, 0.9999))
    scene[2] = scene[2] * 3
    # 20 large, fully opaque Gaussians in front: alpha reaches 0.999 near their centres
    scene[0][:20, :2] *= 0.4
    scene[0][:20, 2] = 1.5 + 0.5 * torch.rand(20, generator=torch.Generator().manual_seed(14), dtype=dt)
    scene[2][:20] = 0.5
    scene[3][:20] = 1.0
    vm, K = camera(24, 20, 30.0, dt)
    p = project_gaussians(*scene[:4], vm, K, 24, 20)
    assert bool((build_pairs(p.means2d, p.conics, scene[3], p.radii, p.depths, 24, 20).alpha >= 0.999).any())
    params = [t.requires_grad_(True) for t in scene] + [vm.requires_grad_(True)]
    g = torch.Generator().manual_seed(13)
    wts = [torch.randn(20, 24, c, generator=g, dtype=dt) for c in (3, 4)] + [torch.randn(20, 24, generator=g, dtype=dt)
                                                                              for _ in range(2)]

    def loss(outs):
        return sum((o * w).sum() for o, w in zip(outs, wts))

    o = render(*scene, vm, K, 24, 20)
    ref_out = brute_force_render(*scene, vm, K, 24, 20)
    assert float(ref_out[3].detach().max()) > 0.9998  # transmittance reaches the 1e-4 cut-off
    mine = torch.autograd.grad(loss([o.color, o.feature, o.depth, o.alpha]), params)
    ref = torch.autograd.grad(loss(ref_out), params)
    for name, a, b in zip(["means", "quats", "scales", "opacities", "colors", "features", "viewmat"], mine, ref):
        assert torch.allclose(a, b, atol=1e-9 * float(b.abs().max()) + 1e-12), name


def test_gradcheck_few_gaussians():
    dt = torch.float64
    scene = random_scene(4, seed=5, dtype=dt, d=2)
    scene[0] = torch.tensor([[0.0, 0.0, 3.0], [0.1, 0.05, 3.5], [-0.1, 0.0, 4.0], [0.05, -0.08, 2.5]], dtype=dt)
    scene[2] = torch.full((4, 3), 0.08, dtype=dt) * torch.tensor([1.0, 0.7, 1.3], dtype=dt)
    vm, K = camera(16, 16, 20.0, dt)
    vm[:3, :3] = torch.eye(3, dtype=dt)
    vm[:3, 3] = 0

    g = torch.Generator().manual_seed(11)
    w = [torch.randn(6, 16, 16, c, generator=g, dtype=dt) for c in (3, 2, 1, 1)]

    def f(means, quats, scales, op, col, feat, viewmat):
        # six random projections of every output: each backward pass checks all outputs at once
        o = render(means, quats, scales, op, col, feat, viewmat, K, 16, 16)
        outs = [o.color, o.feature, o.depth[..., None], o.alpha[..., None]]
        return sum((x[None] * wi).sum(dim=(1, 2, 3)) for x, wi in zip(outs, w))

    inputs = tuple(t.clone().requires_grad_(True) for t in scene) + (vm.clone().requires_grad_(True),)
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("size", [(70, 50), (200, 170)])  # int16 and int32 sort keys
def test_pairs_are_every_covered_pixel_in_depth_order(size):
    w, h = size
    scene = random_scene(400, seed=6)
    vm, K = camera(w, h, f=60.0 * w / 70)
    op = scene[3]
    p = project_gaussians(scene[0], scene[1], scene[2], op, vm, K, w, h)
    pairs = build_pairs(p.means2d, p.conics, op, p.radii, p.depths, w, h)
    # brute force: every pixel against every visible Gaussian, the exact rules of the compositor
    vis = torch.nonzero(p.radii > 0).squeeze(1)
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    dx = xs.reshape(-1, 1) - p.means2d[vis, 0]
    dy = ys.reshape(-1, 1) - p.means2d[vis, 1]
    a, b, c = p.conics[vis].unbind(-1)
    sig = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    covered = (sig <= 4.5) & (op[vis] * torch.exp(-sig) >= 1 / 255)
    pix, gauss = torch.nonzero(covered, as_tuple=True)
    want = set(zip(pix.tolist(), vis[gauss].tolist()))
    kept = pairs.alpha > 0
    gid = pairs.order[pairs.rank]
    got = set(zip(pairs.pix[kept].tolist(), gid[kept].tolist()))
    assert len(want) > 1000 and len(got ^ want) <= 1e-4 * len(want)  # up to rounding at the ellipse's rim
    # pixel-major, depth order within each pixel, CSR pointers consistent
    assert bool((pairs.pix[1:] >= pairs.pix[:-1]).all())
    same = pairs.pix[1:] == pairs.pix[:-1]
    assert bool((pairs.rank[1:][same] > pairs.rank[:-1][same]).all())
    assert bool((p.depths[pairs.order][1:] >= p.depths[pairs.order][:-1]).all())
    assert torch.equal(pairs.crow[1:] - pairs.crow[:-1], torch.bincount(pairs.pix, minlength=w * h))
    # the Gaussian-major order is the same pairs
    assert torch.equal(pairs.g_pix[pairs.perm], pairs.pix)
    assert torch.equal(torch.repeat_interleave(pairs.g_crow[1:] - pairs.g_crow[:-1])[pairs.perm], pairs.rank)


def test_behind_camera_and_far_are_culled():
    means = torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.0, 0.005], [0.0, 0.0, 200.0]])
    n = 3
    out = render(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), torch.full((n, 3), 0.5), torch.full((n,), 0.9),
                 torch.ones(n, 3), None, torch.eye(4), torch.tensor([[50.0, 0, 16], [0, 50.0, 16], [0, 0, 1]]), 32, 32)
    assert torch.equal(out.radii, torch.zeros(3, dtype=torch.int32))
    assert float(out.alpha.abs().max()) == 0.0 and out.feature is None


def test_zero_scale_is_a_point_blurred_by_the_low_pass():
    K = torch.tensor([[50.0, 0, 16], [0, 50.0, 16], [0, 0, 1]])
    means = torch.tensor([[0.0, 0.0, 2.0]], requires_grad=True)
    out = render(means, torch.tensor([[1.0, 0, 0, 0]]), torch.zeros(1, 3), torch.tensor([0.8]), torch.ones(1, 3),
                 None, torch.eye(4), K, 32, 32)
    # 2D covariance is 0.3 I: the centre pixel (16, 16) sees exp(-0.5 * 0.25 / 0.3 * 2)
    expected = 0.8 * math.exp(-0.5 * (0.25 + 0.25) / 0.3)
    assert abs(float(out.alpha[16, 16].detach()) - expected) < 1e-6
    out.color.sum().backward()
    assert torch.isfinite(means.grad).all()


def test_pixel_centre_convention_and_gsplat_K():
    # a Gaussian on the optical axis with the OpenCV principal point at pixel (10, 7) lights that pixel most
    K = gsplat_K(torch.tensor([[40.0, 0, 10.0], [0, 40.0, 7.0], [0, 0, 1]]))
    out = render(torch.tensor([[0.0, 0.0, 2.0]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.04),
                 torch.tensor([0.9]), torch.ones(1, 3), None, torch.eye(4), K, 21, 15)
    iy, ix = divmod(int(out.alpha.argmax()), 21)
    assert (ix, iy) == (10, 7)


@pytest.mark.parametrize("bad", ["nan_means", "neg_scale", "opacity", "shape", "viewmat_nan", "zero_quat", "size"])
def test_bad_input_raises_value_error(bad):
    scene = random_scene(10, seed=7)
    vm, K = camera(16, 16)
    w = h = 16
    if bad == "nan_means":
        scene[0][3, 1] = float("nan")
    elif bad == "neg_scale":
        scene[2][0, 0] = -1.0
    elif bad == "opacity":
        scene[3][0] = 1.5
    elif bad == "shape":
        scene[4] = scene[4][:, :2]
    elif bad == "viewmat_nan":
        vm[0, 0] = float("inf")
    elif bad == "zero_quat":
        scene[1][2] = 0.0
    elif bad == "size":
        w = 0
    with pytest.raises(ValueError):
        render(*scene, vm, K, w, h)


def test_means2d_gradient_is_retained_for_density_control():
    scene = [t.requires_grad_(True) for t in random_scene(50, seed=8)]
    vm, K = camera(32, 24)
    out = render(*scene, vm, K, 32, 24)
    assert isinstance(out, RenderOutput)
    out.means2d.retain_grad()
    out.color.sum().backward()
    vis = out.radii > 0
    assert out.means2d.grad.shape == (50, 2) and float(out.means2d.grad[vis].abs().sum()) > 0
    assert float(out.means2d.grad[~vis].abs().sum()) == 0


def _cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(a.flatten().double(), b.flatten().double(), dim=0))


@pytest.mark.cuda
def test_gsplat_parity():
    """The torch backend against gsplat on one scene (2,000 Gaussians, 64 x 48): images, depth, projected centres,
    radii, and the gradients of a loss on colour, feature and depth for every input and for means2d. Tolerances
    (stated here, not yet measured on a GPU): gsplat composites inside whole tiles past the 3-sigma ellipse and runs
    its own float32 arithmetic, so images agree to a fraction of 1/255 on average, depth to the same fraction of
    the scene depth, centres to 1e-3 px, radii to 1 px on 99% of the Gaussians, and gradients in direction (cosine
    >= 0.98) and size (norms within 10%)."""
    pytest.importorskip("gsplat")
    scene = [t.cuda() if t is not None else None for t in random_scene(2000, seed=10)]
    vm, K = camera(64, 48)
    vm, K = vm.cuda(), K.cuda()
    g = torch.Generator().manual_seed(11)
    w_rgb, w_f, w_d = (torch.randn(48, 64, c, generator=g).cuda() for c in (3, 4, 1))
    outs, grads = [], []
    for backend in ("torch", "gsplat"):
        params = [t.clone().requires_grad_(True) for t in scene]
        out = render(*params, vm, K, 64, 48, backend=backend)
        out.means2d.retain_grad()
        loss = (out.color * w_rgb).sum() + (out.feature * w_f).sum() + (out.depth * w_d[..., 0]).sum()
        loss.backward()
        outs.append(RenderOutput(*(t.detach() for t in (out.color, out.feature, out.depth, out.alpha, out.means2d,
                                                         out.radii))))
        grads.append([p.grad for p in params] + [out.means2d.grad.reshape(-1, 2)])
    a, b = outs
    # images (colour, alpha, feature) and depth (alpha-weighted z)
    assert (a.color - b.color).abs().mean() < 2e-3 and (a.alpha - b.alpha).abs().mean() < 2e-3
    assert (a.feature - b.feature).abs().mean() < 5e-3
    z = float(a.mean_depth()[a.alpha > 0.5].mean())
    assert (a.depth - b.depth).abs().mean() < 2e-3 * z
    both = (a.alpha > 0.5) & (b.alpha > 0.5)
    assert float(both.float().mean()) > 0.3
    assert float(((a.mean_depth() - b.mean_depth()).abs()[both] / z).median()) < 1e-3
    # projection: the same Gaussians on screen, the same centres, the same footprints
    ra, rb = a.radii.reshape(-1), b.radii.reshape(-1)
    vis_a, vis_b = ra > 0, rb > 0
    assert int(vis_a.sum()) > 1000 and float((vis_a != vis_b).float().mean()) < 0.01
    vis = vis_a & vis_b
    assert float((a.means2d.reshape(-1, 2) - b.means2d.reshape(-1, 2))[vis].abs().max()) < 1e-3
    assert float(((ra - rb).abs() <= 1)[vis].float().mean()) > 0.99
    # gradients: means, quats, scales, opacities, colours, features, then means2d (what density control reads)
    names = ["means", "quats", "scales", "opacities", "colors", "features", "means2d"]
    for name, ga, gb in zip(names, *grads, strict=True):
        if name == "means2d":
            ga, gb = ga[vis], gb[vis]
        assert ga is not None and gb is not None and float(ga.norm()) > 0, name
        assert _cosine(ga, gb) >= 0.98, (name, _cosine(ga, gb))
        assert abs(float(ga.norm()) / float(gb.norm()) - 1.0) < 0.10, (name, float(ga.norm()), float(gb.norm()))


def test_renders_without_gradients_go_in_bands_with_the_same_image(monkeypatch):
    """Over BAND_PIXELS a gradient-free render is split into bands of rows (bounded memory); pixels are independent,
    so the image equals the one-piece render, which a gradient-enabled call still makes."""
    import omgs_engine.mapping.render as R

    scene = random_scene(600, 3)
    w, h = 64, 48
    vm, K = camera(w, h)
    bg = torch.tensor([0.2, 0.3, 0.4])
    whole = render(*scene, vm, K, w, h, background=bg)
    calls = []
    real = R.render_torch

    def counting(*a, **k):
        rows = k.get("rows")
        calls.append(a[9] if rows is None else rows[1] - rows[0])  # rows rendered
        return real(*a, **k)

    monkeypatch.setattr(R, "BAND_PIXELS", 64 * 10)
    monkeypatch.setattr(R, "render_torch", counting)
    with torch.no_grad():
        banded = render(*scene, vm, K, w, h, background=bg)
    assert calls == [10, 10, 10, 10, 8]
    for a, b in [(banded.color, whole.color), (banded.feature, whole.feature), (banded.depth, whole.depth),
                 (banded.alpha, whole.alpha)]:
        assert a.shape == b.shape and torch.allclose(a, b, atol=1e-6, rtol=0)
    assert torch.equal(banded.radii, whole.radii)
    calls.clear()
    params = [t.clone().requires_grad_(True) for t in scene]
    render(*params, vm, K, w, h, background=bg).color.sum().backward()
    assert calls == [48]  # with gradients: one piece
