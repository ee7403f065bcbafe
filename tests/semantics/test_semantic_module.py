"""SemanticModule: the ExtraLoss contract, ablation switches, resampling, and a 2D fusion run that must learn."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from omgs_engine.camera import Intrinsics
from omgs_engine.config import SemanticsConfig
from omgs_engine.eval.oracle import OracleEncoder
from omgs_engine.semantics.module import SemanticModule

CLASSES = ["floor", "box", "ball", "lamp"]


def _scene(rng, h=48, w=64):
    """A drawn keyframe: floor (class 0), a two-tone box (class 1), a ball (class 2), a lamp post (class 3)."""
    img = np.zeros((h, w, 3))
    labels = np.zeros((h, w), dtype=np.int64)
    img[:] = (120, 90, 60)
    img[8:30, 6:18] = (40, 150, 40)
    img[8:30, 18:30] = (70, 180, 70)
    labels[8:30, 6:30] = 1
    yy, xx = np.mgrid[:h, :w]
    ball = (yy - 24) ** 2 + (xx - 45) ** 2 < 64
    img[ball] = (200, 40, 40)
    labels[ball] = 2
    img[4:44, 56:60] = (230, 230, 60)
    labels[4:44, 56:60] = 3
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    depth = np.full((h, w), 3.0, dtype=np.float32) - 0.01 * yy  # a tilted floor
    depth[labels == 1] = 2.0
    depth[ball] = 2.5
    k = Intrinsics(60.0, 60.0, (w - 1) / 2, (h - 1) / 2, w, h)
    return img, depth, labels, k


def _module(**over):
    cfg = SemanticsConfig(sample_pixels=400, **over)
    return SemanticModule(cfg, encoder=OracleEncoder(CLASSES, dim=8), encoder_reason="oracle", seed=0)


def _out(feat):
    return SimpleNamespace(feature=feat, color=torch.zeros(*feat.shape[:2], 3))


def test_keyframe_masks_levels_and_memory(rng):
    img, depth, labels, k = _scene(rng)
    mod = _module()
    ks = mod.add_keyframe(0, img, depth, k, labels=labels)
    assert ks.masks.shape[1:] == (48, 64) and len(ks.sizes) == len(ks.masks) > 4
    assert np.all(np.isfinite(ks.sizes)) and ks.embeddings.shape == (len(ks.masks), 8)
    assert len(mod.levels) == 4 and np.all(np.diff(mod.levels) >= 0)
    assert mod.levels[0] == pytest.approx(np.quantile(ks.sizes, 0.125))
    assert mod.levels[-1] == pytest.approx(np.quantile(ks.sizes, 0.875))
    # every class shows up in the bank; no two entries closer than tau_m
    bank = mod.bank.entries
    assert 4 <= len(bank) <= len(ks.masks)
    off = bank @ bank.T - torch.eye(len(bank)) * 2
    assert float(off.max()) < 0.9
    assert (bank @ mod.encoder.class_vectors.T).max(0).values.min() > 0.99


def test_log_level_spacing_reaches_the_module(rng):
    img, depth, labels, k = _scene(rng)
    mod = _module(scale_level_spacing="log")
    ks = mod.add_keyframe(0, img, depth, k, labels=labels)
    lo, hi = ks.sizes.min(), ks.sizes.max()
    assert np.allclose(mod.levels, lo * (hi / lo) ** np.array([0.125, 0.375, 0.625, 0.875]))
    assert not np.allclose(mod.levels, np.quantile(ks.sizes, [0.125, 0.375, 0.625, 0.875]))



def test_loss_is_the_weighted_sum_and_zero_for_mapping_frames(rng):
    img, depth, labels, k = _scene(rng)
    mod = _module()
    mod.add_keyframe(3, img, depth, k, labels=labels)
    feat = torch.randn(48, 64, 16, requires_grad=True)
    loss = mod(_out(feat), SimpleNamespace(id=3, kind="keyframe", intrinsics=k))
    t = mod.last_terms
    assert set(t) == {"corr", "lang"}
    assert loss.item() == pytest.approx(0.05 * t["corr"] + 0.05 * t["lang"], rel=1e-5)
    loss.backward()
    assert feat.grad is not None and feat.grad.abs().sum() > 0
    zero = mod(_out(feat), SimpleNamespace(id=-5, kind="mapping", intrinsics=k))
    assert zero.item() == 0.0
    # a view at half the resolution: masks are resampled (nearest)
    half = k.scaled(32, 24)
    assert torch.isfinite(mod(_out(torch.randn(24, 32, 16)), SimpleNamespace(id=3, kind="keyframe",
                                                                             intrinsics=half)))


def test_ablation_switches(rng):
    img, depth, labels, k = _scene(rng)
    view = SimpleNamespace(id=0, kind="keyframe", intrinsics=k)
    feat = torch.randn(48, 64, 16)
    m = _module(use_contrastive=False)
    m.add_keyframe(0, img, depth, k, labels=labels)
    assert set(m.loss_terms(_out(feat), view)) == {"lang"}
    m = _module(use_regression=False)
    m.add_keyframe(0, img, depth, k, labels=labels)
    assert set(m.loss_terms(_out(feat), view)) == {"corr"}
    m = _module(scale_mode="coarse")
    m.add_keyframe(0, img, depth, k, labels=labels)
    assert m.active_levels() == [float(m.levels[-1])]
    m = _module(scale_mode="fine")
    m.add_keyframe(0, img, depth, k, labels=labels)
    assert m.active_levels() == [float(m.levels[0])]
    m = _module(use_memory=False)
    m.add_keyframe(0, img, depth, k, labels=labels)
    assert len(m.bank) == 0 and not m.readout.use_memory
    assert set(m.loss_terms(_out(feat), view)) == {"corr", "lang"}


def test_no_encoder_still_trains_contrastive_and_says_why_for_text(rng):
    img, depth, _, k = _scene(rng)
    mod = SemanticModule(SemanticsConfig(sample_pixels=300), encoder=None, encoder_reason="no CLIP configured")
    mod.add_keyframe(0, img, depth, k)
    terms = mod.loss_terms(_out(torch.randn(48, 64, 16)), SimpleNamespace(id=0, kind="keyframe", intrinsics=k))
    assert set(terms) == {"corr"}
    with pytest.raises(RuntimeError, match="no CLIP configured"):
        mod.text_labels(torch.randn(4, 4, 16), ["box"])
    assert mod.status()["encoder"] is None


def _fit(mod, k, steps, lr=0.05):
    """Optimise a free feature image (a stand-in for the rendered map) with the module's loss."""
    torch.manual_seed(0)
    feat = torch.nn.Parameter(torch.randn(k.height, k.width, 16) * 0.1)
    opt = torch.optim.Adam([{"params": [feat], "lr": lr}, {"params": list(mod.parameters()), "lr": mod.lr * 3}])
    view = SimpleNamespace(id=0, kind="keyframe", intrinsics=k)
    for _ in range(steps):
        loss = mod(_out(feat), view)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return feat.detach()


def test_2d_fusion_learns_text_segmentation(rng):
    img, depth, labels, k = _scene(rng)
    mod = _module()
    mod.add_keyframe(0, img, depth, k, labels=labels)
    feat = _fit(mod, k, 120)
    pred = mod.text_labels(feat, CLASSES).numpy()
    acc = (pred == labels).mean()
    assert acc > 0.9
    # the 2D mask of "ball" covers the ball and little else
    m = mod.text_mask(feat, "ball").numpy()
    assert (m[labels == 2]).mean() > 0.8 and (labels[m] == 2).mean() > 0.9
    # 3D: one "Gaussian" per pixel, at the pixel's (x, y, depth); the ball's selection sits on the ball
    yy, xx = np.mgrid[:48, :64]
    means = torch.from_numpy(np.stack([xx, yy, depth], -1).reshape(-1, 3)).float()
    sel = mod.text_selection(feat.reshape(-1, 16), means, "ball")
    on_ball = (labels.reshape(-1) == 2)[sel.indices]
    assert sel.count > 0.8 * (labels == 2).sum() and on_ball.mean() > 0.9
    assert abs(sel.centroid[0] - 45) < 2 and abs(sel.centroid[1] - 24) < 2
    # point query on the box at the coarsest level: a segment mostly inside the box
    _, mask = mod.point_selection(feat, 12, 20, 3, feat.reshape(-1, 16), means)
    assert mask[20, 12] and (labels[mask.numpy()] == 1).mean() > 0.8


def test_closed_set_head_learns_labels(rng):
    img, depth, labels, k = _scene(rng)
    mod = _module(closed_set_classes=len(CLASSES), use_regression=False)
    mod.add_keyframe(0, img, depth, k, labels=labels)
    feat = _fit(mod, k, 120)
    assert "ce" in mod.last_terms
    assert (mod.closed_set_labels(feat).numpy() == labels).mean() > 0.9


def test_state_dict_roundtrip(rng):
    img, depth, labels, k = _scene(rng)
    mod = _module()
    mod.add_keyframe(0, img, depth, k, labels=labels)
    sd = mod.state_dict()
    other = _module()
    other.load_state_dict(sd)
    assert torch.equal(other.bank.entries, mod.bank.entries)
    assert np.allclose(other.levels, mod.levels)
    f = torch.randn(5, 16)
    assert torch.allclose(other.decode(f), mod.decode(f))


def test_scale_gates_are_trained_saved_and_snapshotted(rng):
    from omgs_engine.semantics.contrastive import contrastive_loss, multiscale_correspondence
    from omgs_engine.semantics.reader import SemanticReader

    img, depth, labels, k = _scene(rng)
    mod = _module()  # gates on by default
    mod.add_keyframe(0, img, depth, k, labels=labels)
    assert mod.gates is not None and any(p is mod.gates.logits for p in mod.parameters())
    # the module's L_corr is the gated loss over its sampled pixels (replay the same pixel draw)
    feat = torch.randn(48, 64, 16)
    data = mod.keyframes[0].at(64, 48, torch.device("cpu"))
    state = mod._gen.get_state()
    covered = data["covered"]
    pick = covered[torch.randperm(len(covered), generator=mod._gen)[:400]]
    mod._gen.set_state(state)
    terms = mod.loss_terms(_out(feat), SimpleNamespace(id=0, kind="keyframe", intrinsics=k))
    corr = multiscale_correspondence(data["masks"][:, pick].T, data["sizes"], mod.active_levels())
    assert terms["corr"].item() == pytest.approx(contrastive_loss(feat.reshape(-1, 16)[pick], corr,
                                                                  mod.gates().detach()).item(), rel=1e-5)
    before = mod.gates.logits.detach().clone()
    _fit(mod, k, 20)
    assert not torch.equal(mod.gates.logits.detach(), before)  # learned with the read-out
    reader = SemanticReader(mod)
    other = _module(scale_gates=True)
    other.load_state_dict(mod.state_dict())
    assert torch.equal(other.gates.logits, mod.gates.logits)
    with torch.no_grad():
        mod.gates.logits += 1.0
    assert not torch.equal(reader.module.gates.logits, mod.gates.logits)  # the snapshot does not move with training
    with pytest.raises(ValueError, match="scale gates"):
        _module(scale_levels=3, scale_gates=True).load_state_dict(other.state_dict())
    # gates fixed at the prior: not trained, still applied
    fixed = _module(scale_gates=True, scale_gate_learned=False)
    fixed.add_keyframe(0, img, depth, k, labels=labels)
    prior = fixed.gates.logits.detach().clone()
    _fit(fixed, k, 5)
    assert not any(p is fixed.gates.logits for p in fixed.parameters()) and torch.equal(fixed.gates.logits, prior)
    # without gates (the paper's plain form): no gate parameters, the same feature at every level, still a loss
    plain = _module(scale_gates=False)
    plain.add_keyframe(0, img, depth, k, labels=labels)
    assert plain.gates is None and plain.gated(feat, 2) is feat
    assert "corr" in plain.loss_terms(_out(feat), SimpleNamespace(id=0, kind="keyframe", intrinsics=k))


def test_point_query_compares_through_the_level_gate(rng):
    img, depth, labels, k = _scene(rng)
    mod = _module(scale_gates=True)
    mod.add_keyframe(0, img, depth, k, labels=labels)
    with torch.no_grad():  # level 3 sees only channel 15, level 0 only channel 0 (gates ~1 / ~0)
        mod.gates.logits.fill_(-10.0)
        mod.gates.logits[3, 15] = 10.0
        mod.gates.logits[0, 0] = 10.0
    fmap = torch.zeros(1, 5, 16)
    fmap[0, :, 0], fmap[0, :, 15] = -1.0, -1.0  # pixels 2-4 opposite at both levels: the view's median is below 0
    fmap[0, 0, 0], fmap[0, 0, 15] = 1.0, 1.0  # the click
    fmap[0, 1, 15] = 1.0  # pixel 1 agrees in channel 15 only
    means = torch.zeros(5, 3)
    sel, coarse = mod.point_selection(fmap, 0, 0, 3, fmap.reshape(-1, 16), means)
    _, fine = mod.point_selection(fmap, 0, 0, 0, fmap.reshape(-1, 16), means)
    assert coarse[0].tolist() == [True, True, False, False, False] and sel.indices.tolist() == [0, 1]
    assert fine[0].tolist() == [True, False, False, False, False]
    ungated = _module(scale_gates=False)
    ungated.add_keyframe(0, img, depth, k, labels=labels)
    _, plain = ungated.point_selection(fmap, 0, 0, 3, fmap.reshape(-1, 16), means)  # cosine 0 < 0.6
    assert plain[0].tolist() == [True, False, False, False, False]


def test_a_depth_aware_segmenter_gets_the_keyframe_depth_and_intrinsics(rng):
    from omgs_engine.semantics.segmenters import DepthGraphSegmenter, build_segmenter

    img, depth, labels, k = _scene(rng)
    seen = {}

    class Spy(DepthGraphSegmenter):
        def __call__(self, image, depth=None, intrinsics=None):
            seen.update(shape=image.shape, depth=None if depth is None else depth.copy(), intrinsics=intrinsics)
            return super().__call__(image, depth=depth, intrinsics=intrinsics)

    cfg = SemanticsConfig(sample_pixels=400)
    mod = SemanticModule(cfg, segmenter=Spy(min_area=0.01), encoder=OracleEncoder(CLASSES, dim=8),
                         encoder_reason="oracle", seed=0)
    ks = mod.add_keyframe(0, img, depth, k, labels=labels)
    assert seen["shape"] == img.shape and np.array_equal(seen["depth"], depth) and seen["intrinsics"] == k
    assert len(ks.masks) > 0 and np.isfinite(ks.sizes).all()
    assert isinstance(build_segmenter(SemanticsConfig(segmenter="graph_depth")), DepthGraphSegmenter)


def test_keyframe_masks_are_packed_and_only_the_last_used_stay_cached(monkeypatch):
    """A keyframe's masks are kept bit-packed and come back exact; the module keeps the mapping-resolution cache of
    the CACHED_KEYFRAMES keyframes used last only, and a dropped cache is made again the same."""
    from omgs_engine.semantics import module as sm

    rng = np.random.default_rng(3)
    masks = rng.random((7, 12, 20)) > 0.6
    ks = sm.KeyframeSemantics(0, masks, np.ones(7), None, None)
    assert len(ks) == 7 and ks._packed.nbytes * 8 >= masks.size > ks._packed.nbytes * 7
    assert np.array_equal(ks.masks, masks)
    first = {k: v.clone() for k, v in ks.at(10, 6, torch.device("cpu")).items()}
    ks.drop_cache()
    again = ks.at(10, 6, torch.device("cpu"))
    assert all(torch.equal(first[k], again[k]) for k in first)

    monkeypatch.setattr(sm, "CACHED_KEYFRAMES", 2)
    mod = _module()
    for i in range(3):
        mod.commit_keyframe(sm.KeyframeSemantics(i, masks, rng.uniform(0.1, 2.0, 7), None, None))

    class _View:
        kind = "keyframe"

        def __init__(self, i):
            self.id = i

    class _Out:
        feature = torch.zeros(6, 10, mod.cfg.feature_dim)

    for i in range(3):
        mod.loss_terms(_Out(), _View(i))
    assert [bool(mod.keyframes[i]._cache) for i in range(3)] == [False, True, True]
