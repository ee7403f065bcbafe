"""The MASt3R network: official key layout, strict loading of official-format files, outputs, preprocessing."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import torch
from mast3r_scene import tiny_architecture, tiny_net

from omgs_engine.camera import Intrinsics
from omgs_engine.tracking.mast3r.inference import network_geometry, prepare_image
from omgs_engine.tracking.mast3r.model import (
    CheckpointMismatchError,
    Mast3rArchitecture,
    Mast3rNet,
    load_mast3r,
    parse_model_string,
    save_mast3r_checkpoint,
)

OFFICIAL_ARGS = ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
                 "head_type='catmlp+dpt', output_mode='pts3d+desc24', depth_mode=('exp', -inf, inf), "
                 "conf_mode=('exp', 1, inf), enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, "
                 "dec_depth=12, dec_num_heads=12, two_confs=True, desc_conf_mode=('exp', 0, inf))")


def test_official_architecture_key_layout():
    arch = parse_model_string(OFFICIAL_ARGS)
    assert arch == Mast3rArchitecture()
    with torch.device("meta"):
        sd = Mast3rNet(arch).state_dict()
    expect = {
        "mask_token": (1, 1, 768),
        "patch_embed.proj.weight": (1024, 3, 16, 16),
        "enc_blocks.23.attn.qkv.weight": (3072, 1024),
        "enc_norm.weight": (1024,),
        "decoder_embed.weight": (768, 1024),
        "dec_blocks.11.cross_attn.projq.weight": (768, 768),
        "dec_blocks2.11.norm_y.bias": (768,),
        "dec_norm.weight": (768,),
        "downstream_head1.dpt.act_postprocess.0.1.weight": (96, 96, 4, 4),
        "downstream_head2.dpt.act_postprocess.3.1.weight": (768, 768, 3, 3),
        "downstream_head1.dpt.scratch.layer_rn.3.weight": (256, 768, 3, 3),
        "downstream_head1.dpt.scratch.layer4_rn.weight": (256, 768, 3, 3),
        "downstream_head1.dpt.scratch.refinenet4.resConfUnit1.conv1.weight": (256, 256, 3, 3),
        "downstream_head1.dpt.head.4.weight": (4, 128, 1, 1),
        "downstream_head1.head_local_features.fc1.weight": (7168, 1792),
        "downstream_head2.head_local_features.fc2.weight": (6400, 7168),
    }
    for k, shape in expect.items():
        assert tuple(sd[k].shape) == shape, k
    assert not any(k.startswith(("enc_blocks.24", "dec_blocks.12")) for k in sd)
    # the DPT projections are stored under both names, like the checkpoint
    assert sum(k.endswith("_rn.weight") for k in sd) == 8
    n_params = sum(v.numel() for k, v in sd.items() if ".layer_rn." not in k)
    assert 680e6 < n_params < 700e6  # ~689M, the published size of MASt3R ViT-L/ViT-B


def test_model_string_roundtrip_and_refusals():
    arch = tiny_architecture()
    assert parse_model_string(arch.to_model_string()) == arch
    with pytest.raises(ValueError, match="head_type"):
        parse_model_string(OFFICIAL_ARGS.replace("catmlp+dpt", "linear"))
    with pytest.raises(ValueError, match="unknown keyword"):
        parse_model_string(OFFICIAL_ARGS[:-1] + ", bogus=3)")
    with pytest.raises(ValueError, match="constructor"):
        parse_model_string("__import__('os').system('true')")


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "MASt3R_tiny.pth"
    save_mast3r_checkpoint(tiny_net(seed=1), path)
    return path


def test_tiny_official_format_loads_and_predicts(tiny_ckpt):
    raw = torch.load(tiny_ckpt, map_location="cpu", weights_only=False)
    assert set(raw) == {"model", "args"} and isinstance(raw["args"], argparse.Namespace)
    net = load_mast3r(tiny_ckpt)
    assert net.arch == tiny_architecture() and not net.training
    g = torch.Generator().manual_seed(0)
    x1, x2 = torch.rand(2, 3, 48, 64, generator=g) * 2 - 1, torch.rand(2, 3, 48, 64, generator=g) * 2 - 1
    with torch.no_grad():
        o1, o2 = net(x1, x2)
        o1b, o2b = load_mast3r(tiny_ckpt)(x1, x2)
    for o in (o1, o2):
        assert o.pts3d.shape == (2, 48, 64, 3) and o.conf.shape == (2, 48, 64)
        assert o.desc.shape == (2, 48, 64, 24) and o.desc_conf.shape == (2, 48, 64)
        assert torch.isfinite(o.pts3d).all()
        assert (o.conf >= 1.0).all()  # conf_mode ('exp', 1, inf): 1 + exp
        assert (o.desc_conf > 0.0).all()  # desc_conf_mode ('exp', 0, inf)
        assert torch.allclose(o.desc.norm(dim=-1), torch.ones(2, 48, 64), atol=1e-5)
    # deterministic, and batched inference equals one pair at a time
    assert torch.equal(o1.pts3d, o1b.pts3d) and torch.equal(o2.desc, o2b.desc)
    with torch.no_grad():
        s1, s2 = net(x1[1:], x2[1:])
    assert torch.allclose(s1.pts3d[0], o1.pts3d[1], atol=1e-4) and torch.allclose(s2.conf[0], o2.conf[1], atol=1e-4)
    # the two views really differ (asymmetric decoders and heads)
    assert not torch.allclose(o1.pts3d, o2.pts3d)


def test_conf_one_plus_exp_when_configured(tmp_path):
    net = Mast3rNet(tiny_architecture(desc_conf_mode=("exp", 1.0, math.inf))).eval()
    p = tmp_path / "m.pth"
    save_mast3r_checkpoint(net, p)
    with torch.no_grad():
        o1, _ = load_mast3r(p)(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32))
    assert (o1.desc_conf >= 1.0).all()


def _save_raw(path, state, model_str):
    torch.save({"model": state, "args": argparse.Namespace(model=model_str)}, path)


def test_mismatching_files_are_refused_naming_the_key(tmp_path, tiny_ckpt):
    with torch.serialization.safe_globals([argparse.Namespace]):
        raw = torch.load(tiny_ckpt, map_location="cpu", weights_only=True)
    s = raw["args"].model
    bad = dict(raw["model"])
    bad["dec_blocks.1.cross_attn.projk.weight"] = torch.zeros(7, 32)
    _save_raw(tmp_path / "shape.pth", bad, s)
    with pytest.raises(CheckpointMismatchError, match=r"dec_blocks\.1\.cross_attn\.projk\.weight.*\(7, 32\)"):
        load_mast3r(tmp_path / "shape.pth")
    missing = {k: v for k, v in raw["model"].items() if k != "downstream_head2.dpt.head.4.bias"}
    _save_raw(tmp_path / "missing.pth", missing, s)
    with pytest.raises(CheckpointMismatchError, match=r"missing key 'downstream_head2\.dpt\.head\.4\.bias'"):
        load_mast3r(tmp_path / "missing.pth")
    extra = dict(raw["model"], **{"prediction_head.weight": torch.zeros(3)})
    _save_raw(tmp_path / "extra.pth", extra, s)
    with pytest.raises(CheckpointMismatchError, match="unexpected key 'prediction_head.weight'"):
        load_mast3r(tmp_path / "extra.pth")
    # the args say a deeper encoder than the weights hold
    _save_raw(tmp_path / "deeper.pth", raw["model"], s.replace("enc_depth=2", "enc_depth=3"))
    with pytest.raises(CheckpointMismatchError, match=r"missing key 'enc_blocks\.2\."):
        load_mast3r(tmp_path / "deeper.pth")


def test_unsafe_or_foreign_files_are_refused(tmp_path):
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="not a MASt3R checkpoint"):
        load_mast3r(tmp_path / "other.pth")
    torch.save({"model": {}, "args": argparse.Namespace(model="x", fn=np.random.default_rng)}, tmp_path / "evil.pth")
    with pytest.raises(ValueError, match="weights_only"):
        load_mast3r(tmp_path / "evil.pth")
    with pytest.raises(FileNotFoundError):
        load_mast3r(tmp_path / "absent.pth")


@pytest.mark.parametrize("size,wh,expect", [
    (512, (640, 480), (512, 384, 0, 0, 512, 384)),
    (512, (1242, 375), (512, 155, 0, 5, 512, 144)),
    (512, (480, 480), (512, 512, 0, 64, 512, 384)),
    (224, (640, 480), (299, 224, 37, 0, 224, 224)),
])
def test_network_geometry(size, wh, expect):
    got = network_geometry(*wh, size)
    assert got == expect
    assert got[4] % 16 == 0 and got[5] % 16 == 0


def test_prepare_image_keeps_the_projection(rng):
    K = Intrinsics(520.0, 515.0, 318.0, 243.0, 640, 480)
    img = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    ni = prepare_image(img, K, 224)
    assert ni.image.shape == (224, 224, 3) and ni.tensor.shape == (1, 3, 224, 224)
    assert ni.tensor.min() >= -1 and ni.tensor.max() <= 1
    assert (ni.intrinsics.width, ni.intrinsics.height) == (224, 224)
    # a 3D point projects to corresponding places: network pixel = (original pixel + 0.5) * s - 0.5 - crop offset
    X = np.array([0.3, -0.2, 2.0])
    u0 = K.K @ X / X[2]
    u1 = ni.intrinsics.K @ X / X[2]
    rw, rh, x0, y0, _, _ = network_geometry(640, 480, 224)
    assert np.allclose(u1[:2], [(u0[0] + 0.5) * rw / 640 - 0.5 - x0, (u0[1] + 0.5) * rh / 480 - 0.5 - y0])
    with pytest.raises(ValueError, match="intrinsics"):
        prepare_image(img[:100], K, 224)


def test_outputs_match_the_reference_implementation():
    """Weights derived from the key names only, fed to our network and (offline, once) to NAVER's reference code;
    the reference outputs (every 4th pixel) are stored in data/reference_tiny_outputs.npz, produced with naver/mast3r
    f5209afc, naver/dust3r 4c24a6eb and naver/croco d7de0705 (their pure-PyTorch RoPE). No reference code is in omgs."""
    from pathlib import Path

    from mast3r_scene import REFERENCE_MODEL_STRING, deterministic_state, reference_inputs

    ref = np.load(Path(__file__).parent / "data" / "reference_tiny_outputs.npz")
    net = Mast3rNet(parse_model_string(REFERENCE_MODEL_STRING)).eval()
    net.load_state_dict(deterministic_state(net.state_dict()), strict=True)
    x1, x2 = reference_inputs()
    with torch.no_grad():
        o1, o2 = net(x1, x2)
    for v, o in (("1", o1), ("2", o2)):
        for k in ("pts3d", "conf", "desc", "desc_conf"):
            got = getattr(o, k)[0].numpy()[::4, ::4]
            exp = ref[f"{k}_{v}"]
            assert got.shape == exp.shape
            np.testing.assert_allclose(got, exp, rtol=2e-4, atol=2e-5, err_msg=f"{k} of view {v}")
