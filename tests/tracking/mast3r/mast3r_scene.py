"""Analytic pointmaps for the tests: the synthetic scene's GT depth lifted with known poses."""

from __future__ import annotations

import numpy as np
import torch

from omgs_engine.datasets.synthetic import render_sequence


def pointmap(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[H, W] depth -> [H, W, 3] camera-frame points."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], -1)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_wc of a camera at ``eye`` looking at ``target`` (z forward, world z up, x right, y down)."""
    f = target - eye
    f = f / np.linalg.norm(f)
    x = np.cross(f, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, f], axis=1)
    T[:3, 3] = eye
    return T


def world_descriptors(Xw: np.ndarray, dim: int = 24, seed: int = 0) -> np.ndarray:
    """View-independent unit descriptors from world positions (random Fourier features)."""
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(3, dim)) * 6.0
    ph = rng.uniform(0, 2 * np.pi, dim)
    d = np.sin(Xw @ B + ph)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def two_views(seed: int = 3, i: int = 0, j: int = 4, width: int = 64, height: int = 48):
    seq = render_sequence(seed, frames=max(i, j) + 1, width=width, height=height)
    frames = list(seq)
    fi, fj = frames[i], frames[j]
    K = fi.intrinsics.K
    Xi, Xj = pointmap(fi.depth.astype(np.float64), K), pointmap(fj.depth.astype(np.float64), K)
    return fi, fj, Xi, Xj, K


def to_t(a: np.ndarray, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)


def tiny_architecture(**kw):
    """A tiny configuration of the MASt3R architecture (2 encoder and 4 decoder blocks, width 32)."""
    from omgs_engine.tracking.mast3r.model import Mast3rArchitecture

    base = {"enc_embed_dim": 32, "enc_depth": 2, "enc_num_heads": 2, "dec_embed_dim": 32, "dec_depth": 4,
            "dec_num_heads": 2, "dpt_feature_dim": 16, "dpt_layer_dims": (8, 8, 16, 16), "img_size": (64, 64)}
    base.update(kw)
    return Mast3rArchitecture(**base)


def tiny_net(seed: int = 0, plane_depth: float | None = None, desc_conf_logit: float = 1.0):
    """A random tiny network. With ``plane_depth`` its DPT predicts the point (0, 0, plane_depth) at every pixel
    (a fronto-parallel plane once constrained to the calibrated rays) and desc_conf = exp(desc_conf_logit)."""
    import math

    from omgs_engine.tracking.mast3r.model import Mast3rNet

    torch.manual_seed(seed)
    net = Mast3rNet(tiny_architecture())
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.5 / p[0].numel() ** 0.5) if p.ndim > 1 else p.zero_()
        for m in net.modules():
            if isinstance(m, torch.nn.LayerNorm):
                m.weight.fill_(1.0)
        if plane_depth is not None:
            for head in (net.downstream_head1, net.downstream_head2):
                last = head.dpt.head[4]
                last.weight.zero_()
                last.bias.copy_(torch.tensor([0.0, 0.0, math.log1p(plane_depth), 1.0]))
                fc2 = head.head_local_features.fc2
                d = net.arch.desc_dim
                # desc_conf channel (the last of every pixel's group) -> constant logit
                w = fc2.weight.view(d + 1, -1, fc2.weight.shape[1])
                w[d].zero_()
                fc2.bias.view(d + 1, -1)[d].fill_(desc_conf_logit)
    return net.eval()


class PointmapOracle:
    """Ground-truth stand-in for the network, with Mast3rInference's encode / decode / mono API.

    Images are recognised by their pixels (the frames must be at the network resolution). decode returns the GT
    pointmap of view 1 and view 2's GT points in view 1's camera (optionally with multiplicative depth noise),
    descriptors from world positions, and constant confidences. Encoder "tokens" are the camera centre and viewing
    direction, so pooled-feature retrieval finds nearby views. Frames in ``corrupt`` get random pointmaps.
    """

    def __init__(self, frames, noise: float = 0.0, conf: float = 5.0, seed: int = 0, corrupt: set[int] = frozenset()):
        self.device = torch.device("cpu")
        self._views = {}
        self._keys = {}
        self.noise, self.conf = noise, conf
        self._rng = np.random.default_rng(seed)
        for n, f in enumerate(frames):
            self._keys[f.image.tobytes()] = n
            K = f.intrinsics.K
            X = pointmap(f.depth.astype(np.float64), K)
            if n in corrupt:  # a view the "network" gets completely wrong
                X = self._rng.uniform(0.5, 8.0, size=X.shape[:2] + (1,)) * self._rng.normal(size=X.shape)
            Xw = X @ f.gt_T_wc[:3, :3].T + f.gt_T_wc[:3, 3]
            self._views[n] = (f.gt_T_wc, X, world_descriptors(Xw))

    def encode(self, img: torch.Tensor):
        from omgs_engine.tracking.mast3r.model import Encoded

        B, _, h, w = img.shape
        u8 = ((img + 1) * 127.5).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
        ids = [self._keys[u8[b].tobytes()] for b in range(B)]
        feat = torch.zeros(B, 1, 8)
        pos = torch.zeros(B, 1, 2, dtype=torch.long)
        for b, i in enumerate(ids):
            T = self._views[i][0]
            feat[b, 0, :3] = torch.as_tensor(T[:3, 3])
            feat[b, 0, 3:6] = torch.as_tensor(T[:3, 2]) * 2.0
            pos[b, 0, 0] = i
        return Encoded(feat, pos, (h, w))

    def _pair(self, i: int, j: int):
        Ti, Xi, Di = self._views[i]
        Tj, Xj, Dj = self._views[j]
        T = np.linalg.inv(Ti) @ Tj
        Xji = Xj @ T[:3, :3].T + T[:3, 3]
        if self.noise > 0:
            Xi = Xi * (1 + self.noise * self._rng.normal(size=Xi.shape[:2] + (1,)))
            Xji = Xji * (1 + self.noise * self._rng.normal(size=Xji.shape[:2] + (1,)))
        return (Xi, Di), (Xji, Dj)

    def decode(self, e1, e2):
        from omgs_engine.tracking.mast3r.model import PairOutput

        outs = ([], []), ([], [])
        for b in range(e1.pos.shape[0]):
            pair = self._pair(int(e1.pos[b, 0, 0]), int(e2.pos[b, 0, 0]))
            for v in range(2):
                outs[v][0].append(to_t(pair[v][0]))
                outs[v][1].append(to_t(pair[v][1]))
        res = []
        for X, D in outs:
            X, D = torch.stack(X), torch.stack(D)
            c = torch.full(X.shape[:3], self.conf)
            res.append(PairOutput(X, c, D, c.clone()))
        return res[0], res[1]

    def mono(self, e):
        return self.decode(e, e)[0]


# A small configuration of the official architecture (official DPT widths) used for the reference-output test.
REFERENCE_MODEL_STRING = (
    "AsymmetricMASt3R(enc_depth=3, dec_depth=10, enc_embed_dim=64, dec_embed_dim=48, enc_num_heads=4, "
    "dec_num_heads=4, pos_embed='RoPE100', patch_embed_cls='PatchEmbedDust3R', img_size=(512, 512), "
    "head_type='catmlp+dpt', output_mode='pts3d+desc24', depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), "
    "two_confs=True, desc_conf_mode=('exp', 0, inf), landscape_only=False)")


def deterministic_state(shapes: dict) -> dict:
    """Weights that depend only on each key's name and shape (so two implementations with the same keys get the same
    network). ``shapes``: key -> tensor (only .shape is read). The DPT projections stored under two names get one value."""
    import re
    import zlib

    out = {}
    for k, v in shapes.items():
        canon = re.sub(r"scratch\.layer(\d)_rn", lambda m: f"scratch.layer_rn.{int(m.group(1)) - 1}", k)
        g = torch.Generator().manual_seed(zlib.crc32(canon.encode()))
        shape = tuple(v.shape)
        x = torch.randn(shape, generator=g)
        if len(shape) > 1:
            fan_in = int(np.prod(shape[1:]))
            x = x * (0.5 / fan_in ** 0.5)
        elif "norm" in k and k.endswith(".weight"):
            x = 1.0 + 0.1 * x
        else:
            x = 0.1 * x
        out[k] = x
    return out


def reference_inputs() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1234)
    return torch.rand(1, 3, 32, 48, generator=g) * 2 - 1, torch.rand(1, 3, 32, 48, generator=g) * 2 - 1


class GtGeometry:
    """A loaded network (a :class:`Mast3rInference`) whose pointmaps are replaced by the ground truth of ``frames``
    (their depth and relative poses, as :class:`PointmapOracle` computes them); its confidences and descriptors are
    the network's. The frontend then has to recover the true motion through the network's other outputs."""

    def __init__(self, inference, frames):
        self.net, self.oracle, self.device = inference, PointmapOracle(frames), inference.device
        self._gt = {}  # id(encoding the frontend holds) -> the oracle's encoding of the same image

    def encode(self, img):
        e = self.net.encode(img)
        self._gt[id(e)] = self.oracle.encode(img)
        return e

    def decode(self, e1, e2):
        import dataclasses

        n1, n2 = self.net.decode(e1, e2)
        g1, g2 = self.oracle.decode(self._gt[id(e1)], self._gt[id(e2)])
        return dataclasses.replace(n1, pts3d=g1.pts3d), dataclasses.replace(n2, pts3d=g2.pts3d)

    def mono(self, e):
        return self.decode(e, e)[0]
