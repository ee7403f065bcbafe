"""PSNR / SSIM known answers; LPIPS against an nn.Module reference built from the same official-format weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from omgs_engine.eval.images import ALEX_CONVS, LPIPS_BACKBONE_FILE, LPIPS_LINEAR_FILE, load_lpips, psnr, ssim


def test_psnr_known_answer(rng):
    a = rng.uniform(0.2, 0.8, (16, 16, 3))
    assert psnr(a, a + 0.1) == pytest.approx(20.0)  # mse 0.01
    assert psnr(a, a) == float("inf")
    with pytest.raises(ValueError, match="float"):
        psnr((a * 255).astype(np.uint8), (a * 255).astype(np.uint8))
    with pytest.raises(ValueError, match="same shape"):
        psnr(a, a[:8])


def test_ssim_properties(rng):
    a = rng.uniform(0, 1, (32, 32, 3))
    assert ssim(a, a) == pytest.approx(1.0)
    noisy = np.clip(a + rng.normal(0, 0.2, a.shape), 0, 1)
    blurred = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1)
    assert ssim(a, noisy) < ssim(a, blurred) < 1.0
    from skimage.metrics import structural_similarity

    ref = structural_similarity(a, noisy, channel_axis=2, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                use_sample_covariance=False)
    assert ssim(a, noisy) == pytest.approx(ref)


def _write_random_lpips(folder, seed=0):
    g = torch.Generator().manual_seed(seed)
    backbone = {}
    for idx, cin, cout, k, _, _ in ALEX_CONVS:
        backbone[f"features.{idx}.weight"] = torch.randn(cout, cin, k, k, generator=g) * (2.0 / (cin * k * k)) ** 0.5
        backbone[f"features.{idx}.bias"] = torch.randn(cout, generator=g) * 0.01
    backbone["classifier.1.weight"] = torch.zeros(4, 4)  # torchvision's file has more keys; they are ignored
    linear = {f"lin{i}.model.1.weight": torch.rand(1, c[2], 1, 1, generator=g) for i, c in enumerate(ALEX_CONVS)}
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(backbone, folder / LPIPS_BACKBONE_FILE)
    torch.save(linear, folder / LPIPS_LINEAR_FILE)
    return backbone, linear


def _reference_lpips(backbone, linear, a, b):
    """LPIPS by the formula of Zhang et al., with torchvision's AlexNet layout rebuilt from nn modules."""
    nn = torch.nn
    features = nn.Sequential(
        nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(), nn.MaxPool2d(3, 2), nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(),
        nn.MaxPool2d(3, 2), nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(), nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
        nn.Conv2d(256, 256, 3, padding=1), nn.ReLU())
    features.load_state_dict({k[len("features."):]: v for k, v in backbone.items() if k.startswith("features.")})
    taps = (1, 4, 7, 9, 11)
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def feats(x):
        x = (torch.from_numpy(x.transpose(2, 0, 1)).float()[None] * 2 - 1 - shift) / scale
        out = []
        for i, layer in enumerate(features):
            x = layer(x)
            if i in taps:
                out.append(x / (x.norm(dim=1, keepdim=True) + 1e-10))
        return out

    with torch.no_grad():
        return float(sum(((f0 - f1) ** 2 * linear[f"lin{k}.model.1.weight"]).sum(1).mean()
                         for k, (f0, f1) in enumerate(zip(feats(a), feats(b)))))


def test_lpips_unavailable_reasons(tmp_path):
    model, why = load_lpips(None)
    assert model is None and "no weights folder" in why
    model, why = load_lpips(tmp_path)
    assert model is None and LPIPS_BACKBONE_FILE in why
    torch.save({"features.0.weight": torch.zeros(1)}, tmp_path / LPIPS_BACKBONE_FILE)
    torch.save({}, tmp_path / LPIPS_LINEAR_FILE)
    model, why = load_lpips(tmp_path)
    assert model is None and "features.0" in why


def test_lpips_matches_reference(tmp_path, rng):
    backbone, linear = _write_random_lpips(tmp_path)
    model, why = load_lpips(tmp_path)
    assert why is None
    a = rng.uniform(0, 1, (64, 80, 3))
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1)
    d = model(a, b)
    assert model(a, a) == pytest.approx(0.0, abs=1e-7)
    assert d > 0 and d == pytest.approx(model(b, a), rel=1e-5)
    assert d == pytest.approx(_reference_lpips(backbone, linear, a, b), rel=1e-4)
    with pytest.raises(ValueError, match="32x32"):
        model(a[:16, :16], b[:16, :16])
