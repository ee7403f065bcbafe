"""The MASt3R network (ViT-L encoder, two cross-attending ViT-B decoders, DPT + MLP heads) and its checkpoint loader.

Written for omgs so that the official checkpoint ``MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth`` (a dict with
``model`` = state dict and ``args`` = argparse.Namespace whose ``model`` field is the constructor string) loads with
strict key and shape matching. Module names follow the checkpoint's keys (``enc_blocks.i.attn.qkv``,
``dec_blocks2.i.cross_attn.projq``, ``downstream_head1.dpt.scratch.refinenet4...``,
``downstream_head1.head_local_features.fc1`` ...); the code itself is our own.

The architecture configuration is read from ``args.model`` (parsed, never evaluated), so a tiny configuration of the
same architecture saved in the same format loads through the same loader. Two keywords that the official constructor
does not know, ``dpt_feature_dim`` and ``dpt_layer_dims``, let tests shrink the DPT head (official: 256 and
(96, 192, 384, 768)).

Forward conventions (as MASt3R): images ``[B, 3, H, W]`` float normalised to [-1, 1], H and W multiples of the patch
size. For a pair (view 1, view 2) both pointmaps come out in view 1's camera frame. Outputs per view: ``pts3d``
``[B, H, W, 3]``, ``conf`` ``[B, H, W]`` (``vmin + exp``, >= 1), ``desc`` ``[B, H, W, D]`` unit-norm, ``desc_conf``
``[B, H, W]`` (``vmin + exp``).
"""

from __future__ import annotations

import argparse
import ast
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

Mode = tuple[str, float, float]

__all__ = [
    "CheckpointMismatchError",
    "Mast3rArchitecture",
    "Mast3rNet",
    "PairOutput",
    "load_mast3r",
    "parse_model_string",
    "save_mast3r_checkpoint",
]


class CheckpointMismatchError(ValueError):
    """The checkpoint's keys or shapes do not match the architecture its ``args`` describe."""


# ----------------------------------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class Mast3rArchitecture:
    """Hyper-parameters of the network; defaults are the official ViT-L / ViT-B 512 catmlp+dpt metric model."""

    enc_embed_dim: int = 1024
    enc_depth: int = 24
    enc_num_heads: int = 16
    dec_embed_dim: int = 768
    dec_depth: int = 12
    dec_num_heads: int = 12
    patch_size: int = 16
    mlp_ratio: float = 4.0
    rope_freq: float = 100.0
    img_size: tuple[int, int] = (512, 512)
    desc_dim: int = 24
    two_confs: bool = True
    depth_mode: Mode = ("exp", -math.inf, math.inf)
    conf_mode: Mode = ("exp", 1.0, math.inf)
    desc_conf_mode: Mode = ("exp", 0.0, math.inf)
    norm_im2_in_dec: bool = True
    dpt_feature_dim: int = 256
    dpt_layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768)

    def __post_init__(self) -> None:
        for name in ("enc_embed_dim", "enc_depth", "enc_num_heads", "dec_embed_dim", "dec_depth", "dec_num_heads",
                     "patch_size", "desc_dim", "dpt_feature_dim"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.enc_embed_dim % self.enc_num_heads or self.dec_embed_dim % self.dec_num_heads:
            raise ValueError("embedding widths must be divisible by the number of heads")
        if (self.enc_embed_dim // self.enc_num_heads) % 4 or (self.dec_embed_dim // self.dec_num_heads) % 4:
            raise ValueError("RoPE2D needs a head width divisible by 4")
        if self.dec_depth < 4:
            raise ValueError(f"the DPT head hooks four decoder layers; dec_depth must be >= 4, got {self.dec_depth}")
        if self.depth_mode[0] not in ("exp", "linear", "square"):
            raise ValueError(f"unsupported depth_mode {self.depth_mode}")
        for m in (self.conf_mode, self.desc_conf_mode):
            if m[0] not in ("exp", "sigmoid"):
                raise ValueError(f"unsupported confidence mode {m}")

    @property
    def dpt_hooks(self) -> tuple[int, int, int, int]:
        """Indices into [encoder output, decoder block 1..L] that feed the DPT (MASt3R: 0, L/2, 3L/4, L)."""
        L = self.dec_depth
        return (0, L * 2 // 4, L * 3 // 4, L)

    def to_model_string(self) -> str:
        """The constructor string in the official ``args.model`` format (omgs-only keywords when non-default)."""
        kw = [
            f"enc_depth={self.enc_depth}", f"dec_depth={self.dec_depth}", f"enc_embed_dim={self.enc_embed_dim}",
            f"dec_embed_dim={self.dec_embed_dim}", f"enc_num_heads={self.enc_num_heads}",
            f"dec_num_heads={self.dec_num_heads}", f"pos_embed='RoPE{self.rope_freq:g}'",
            "patch_embed_cls='PatchEmbedDust3R'", f"img_size={tuple(self.img_size)!r}",
            f"patch_size={self.patch_size}", f"mlp_ratio={self.mlp_ratio!r}", "head_type='catmlp+dpt'",
            f"output_mode='pts3d+desc{self.desc_dim}'", f"depth_mode={_mode_str(self.depth_mode)}",
            f"conf_mode={_mode_str(self.conf_mode)}", f"desc_conf_mode={_mode_str(self.desc_conf_mode)}",
            f"two_confs={self.two_confs}", "landscape_only=False",
        ]
        if not self.norm_im2_in_dec:
            kw.append("norm_im2_in_dec=False")
        if self.dpt_feature_dim != 256:
            kw.append(f"dpt_feature_dim={self.dpt_feature_dim}")
        if tuple(self.dpt_layer_dims) != (96, 192, 384, 768):
            kw.append(f"dpt_layer_dims={tuple(self.dpt_layer_dims)!r}")
        return "AsymmetricMASt3R(" + ", ".join(kw) + ")"


def _mode_str(m: Mode) -> str:
    def f(v: float) -> str:
        return "inf" if v == math.inf else "-inf" if v == -math.inf else repr(float(v))

    return f"('{m[0]}', {f(m[1])}, {f(m[2])})"


def _literal(node: ast.AST) -> Any:
    """ast.literal_eval that also knows the names ``inf`` / ``-inf`` / ``True`` / ``False`` / ``None``."""
    if isinstance(node, ast.Name):
        consts = {"inf": math.inf, "True": True, "False": False, "None": None}
        if node.id in consts:
            return consts[node.id]
        raise ValueError(f"unsupported name {node.id!r} in model string")
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return -_literal(node.operand)
    if isinstance(node, ast.Tuple | ast.List):
        return tuple(_literal(e) for e in node.elts)
    if isinstance(node, ast.Constant):
        return node.value
    raise ValueError(f"unsupported expression in model string: {ast.dump(node)}")


# Keywords of the official constructors we accept but that do not change the inference graph.
_IGNORED_KW = {"landscape_only", "freeze", "patch_embed_cls", "mask_ratio", "desc_mode", "norm_layer"}


def parse_model_string(model: str) -> Mast3rArchitecture:
    """Parse ``args.model`` (e.g. ``"AsymmetricMASt3R(enc_depth=24, ...)"``) into an architecture, without eval."""
    try:
        tree = ast.parse(model.strip(), mode="eval")
    except SyntaxError as e:
        raise ValueError(f"cannot parse checkpoint model string {model!r}: {e}") from None
    call = tree.body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name):
        raise ValueError(f"checkpoint model string is not a constructor call: {model!r}")  # noqa: TRY004
    if call.func.id != "AsymmetricMASt3R":
        raise ValueError(f"expected an AsymmetricMASt3R checkpoint, got {call.func.id}")
    if call.args:
        raise ValueError("positional arguments in the model string are not supported")
    kw = {k.arg: _literal(k.value) for k in call.keywords}
    # CroCoNet / AsymmetricCroCo3DStereo / AsymmetricMASt3R constructor defaults where a keyword is absent.
    out: dict[str, Any] = {
        "enc_embed_dim": 768, "enc_depth": 12, "enc_num_heads": 12, "dec_embed_dim": 512, "dec_depth": 8,
        "dec_num_heads": 16, "patch_size": 16, "mlp_ratio": 4.0, "img_size": (224, 224), "two_confs": False,
        "depth_mode": ("exp", -math.inf, math.inf), "conf_mode": ("exp", 1.0, math.inf), "norm_im2_in_dec": True,
    }
    pos_embed = kw.pop("pos_embed", "cosine")
    if not str(pos_embed).startswith("RoPE"):
        raise ValueError(f"only RoPE positional embeddings are supported, got pos_embed={pos_embed!r}")
    out["rope_freq"] = float(str(pos_embed)[4:])
    head_type = kw.pop("head_type", "linear")
    if head_type != "catmlp+dpt":
        raise ValueError(f"only head_type='catmlp+dpt' is supported, got {head_type!r}")
    output_mode = kw.pop("output_mode", "pts3d")
    if not str(output_mode).startswith("pts3d+desc"):
        raise ValueError(f"only output_mode='pts3d+descN' is supported, got {output_mode!r}")
    out["desc_dim"] = int(str(output_mode)[len("pts3d+desc"):])
    desc_conf_mode = kw.pop("desc_conf_mode", None)
    for k in list(kw):
        if k in _IGNORED_KW:
            kw.pop(k)
    known = {f.name for f in fields(Mast3rArchitecture)}
    for k, v in kw.items():
        if k not in known:
            raise ValueError(f"unknown keyword {k!r} in checkpoint model string")
        out[k] = v
    img = out["img_size"]
    out["img_size"] = (int(img), int(img)) if isinstance(img, int | float) else tuple(int(x) for x in img)
    out["desc_conf_mode"] = tuple(desc_conf_mode) if desc_conf_mode is not None else tuple(out["conf_mode"])
    out["depth_mode"], out["conf_mode"] = tuple(out["depth_mode"]), tuple(out["conf_mode"])
    if "dpt_layer_dims" in out:
        out["dpt_layer_dims"] = tuple(int(x) for x in out["dpt_layer_dims"])
    return Mast3rArchitecture(**out)


# ----------------------------------------------------------------------------------------------------- building blocks


class RoPE2D(nn.Module):
    """2D rotary position embedding: half the channels rotate with the token row, half with its column."""

    def __init__(self, freq: float = 100.0):
        super().__init__()
        self.freq = float(freq)

    def _rotate(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        # x: [B, heads, N, d]; pos: [B, N] integer
        d = x.shape[-1]
        inv = 1.0 / (self.freq ** (torch.arange(0, d, 2, device=x.device, dtype=torch.float32) / d))  # [d/2]
        ang = pos.to(torch.float32)[..., None] * inv  # [B, N, d/2]
        ang = torch.cat([ang, ang], dim=-1)[:, None].to(x.dtype)  # [B, 1, N, d]
        x1, x2 = x[..., : d // 2], x[..., d // 2:]
        rot = torch.cat([-x2, x1], dim=-1)
        return x * ang.cos() + rot * ang.sin()

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """x: [B, heads, N, d]; pos: [B, N, 2] (row, column)."""
        y, xx = x.chunk(2, dim=-1)
        return torch.cat([self._rotate(y, pos[..., 0]), self._rotate(xx, pos[..., 1])], dim=-1)


class Mlp(nn.Module):
    def __init__(self, dim_in: int, hidden: int, dim_out: int):
        super().__init__()
        self.fc1 = nn.Linear(dim_in, hidden)
        self.fc2 = nn.Linear(hidden, dim_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


def _heads(x: torch.Tensor, n: int) -> torch.Tensor:
    B, N, C = x.shape
    return x.view(B, N, n, C // n).transpose(1, 2)


class SelfAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int, rope: RoPE2D):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k = self.rope(q, pos), self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class CrossAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int, rope: RoPE2D):
        super().__init__()
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, mem: torch.Tensor, xpos: torch.Tensor, mpos: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        q = self.rope(_heads(self.projq(x), self.num_heads), xpos)
        k = self.rope(_heads(self.projk(mem), self.num_heads), mpos)
        v = _heads(self.projv(mem), self.num_heads)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class EncoderBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, rope: RoPE2D):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = SelfAttention(dim, num_heads, rope)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), pos)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """Self-attention, cross-attention to the other view's tokens, MLP (pre-norm residuals)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, rope: RoPE2D, norm_mem: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = SelfAttention(dim, num_heads, rope)
        self.cross_attn = CrossAttention(dim, num_heads, rope)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.norm3 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim)
        self.norm_y = nn.LayerNorm(dim, eps=1e-6) if norm_mem else nn.Identity()

    def forward(self, x: torch.Tensor, y: torch.Tensor, xpos: torch.Tensor, ypos: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), xpos)
        x = x + self.cross_attn(self.norm2(x), self.norm_y(y), xpos, ypos)
        return x + self.mlp(self.norm3(x))


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """img [B, 3, H, W] -> tokens [B, N, C], positions [B, N, 2] (row, column), row-major."""
        B = img.shape[0]
        x = self.proj(img)
        h, w = x.shape[-2:]
        rows = torch.arange(h, device=img.device).repeat_interleave(w)
        cols = torch.arange(w, device=img.device).repeat(h)
        pos = torch.stack([rows, cols], -1)[None].expand(B, -1, -1).contiguous()
        return x.flatten(2).transpose(1, 2), pos


# ----------------------------------------------------------------------------------------------------- DPT head


class _ResidualConv(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class _Fusion(nn.Module):
    """DPT refinement stage: optionally add a residual-refined skip, refine, upsample x2, 1x1 conv."""

    def __init__(self, c: int):
        super().__init__()
        self.out_conv = nn.Conv2d(c, c, 1)
        self.resConfUnit1 = _ResidualConv(c)
        self.resConfUnit2 = _ResidualConv(c)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class _Upsample(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class _Scratch(nn.Module):
    def __init__(self, layer_dims: tuple[int, ...], c: int):
        super().__init__()
        convs = [nn.Conv2d(d, c, 3, padding=1, bias=False) for d in layer_dims]
        # The checkpoint stores these convolutions under both names (layerN_rn and layer_rn.N-1).
        self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn = convs
        self.layer_rn = nn.ModuleList(convs)
        self.refinenet1, self.refinenet2, self.refinenet3, self.refinenet4 = (_Fusion(c) for _ in range(4))


class DPT(nn.Module):
    """Dense prediction from four token layers (hooks) to a full-resolution [B, out_ch, H, W] map."""

    def __init__(self, arch: Mast3rArchitecture, out_ch: int):
        super().__init__()
        ld, c = arch.dpt_layer_dims, arch.dpt_feature_dim
        ed, dd = arch.enc_embed_dim, arch.dec_embed_dim
        self.hooks = arch.dpt_hooks
        self.patch_size = arch.patch_size
        self.act_postprocess = nn.ModuleList([
            nn.Sequential(nn.Conv2d(ed, ld[0], 1), nn.ConvTranspose2d(ld[0], ld[0], 4, stride=4)),
            nn.Sequential(nn.Conv2d(dd, ld[1], 1), nn.ConvTranspose2d(ld[1], ld[1], 2, stride=2)),
            nn.Sequential(nn.Conv2d(dd, ld[2], 1)),
            nn.Sequential(nn.Conv2d(dd, ld[3], 1), nn.Conv2d(ld[3], ld[3], 3, stride=2, padding=1)),
        ])
        self.scratch = _Scratch(ld, c)
        last = c // 2
        self.head = nn.Sequential(nn.Conv2d(c, c // 2, 3, padding=1), _Upsample(),
                                  nn.Conv2d(c // 2, last, 3, padding=1), nn.ReLU(), nn.Conv2d(last, out_ch, 1))

    def forward(self, tokens: list[torch.Tensor], hw: tuple[int, int]) -> torch.Tensor:
        h, w = hw[0] // self.patch_size, hw[1] // self.patch_size
        feats = []
        for i, hook in enumerate(self.hooks):
            t = tokens[hook]
            x = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], h, w)
            feats.append(self.scratch.layer_rn[i](self.act_postprocess[i](x)))
        s = self.scratch
        p4 = s.refinenet4(feats[3])[:, :, : feats[2].shape[2], : feats[2].shape[3]]
        p3 = s.refinenet3(p4, feats[2])
        p2 = s.refinenet2(p3, feats[1])
        p1 = s.refinenet1(p2, feats[0])
        return self.head(p1)


class CatMlpDptHead(nn.Module):
    """DPT for pts3d + conf; an MLP on [encoder, decoder] tokens, pixel-shuffled, for desc + desc_conf."""

    def __init__(self, arch: Mast3rArchitecture):
        super().__init__()
        self.arch = arch
        self.dpt = DPT(arch, 4)
        idim = arch.enc_embed_dim + arch.dec_embed_dim
        self.head_local_features = Mlp(idim, int(4 * idim), (arch.desc_dim + int(arch.two_confs)) * arch.patch_size ** 2)

    def forward(self, tokens: list[torch.Tensor], hw: tuple[int, int]) -> dict[str, torch.Tensor]:
        a = self.arch
        H, W = hw
        geo = self.dpt(tokens, hw)  # [B, 4, H, W]
        cat = torch.cat([tokens[0], tokens[-1]], dim=-1)
        B = cat.shape[0]
        loc = self.head_local_features(cat).transpose(1, 2).reshape(B, -1, H // a.patch_size, W // a.patch_size)
        loc = F.pixel_shuffle(loc, a.patch_size)  # [B, D (+1), H, W]
        fmap = torch.cat([geo, loc], dim=1).permute(0, 2, 3, 1)
        out = {"pts3d": _reg_points(fmap[..., 0:3], a.depth_mode), "conf": _reg_conf(fmap[..., 3], a.conf_mode)}
        desc = fmap[..., 4: 4 + a.desc_dim]
        out["desc"] = desc / desc.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        if a.two_confs:
            out["desc_conf"] = _reg_conf(fmap[..., 4 + a.desc_dim], a.desc_conf_mode)
        else:
            out["desc_conf"] = out["conf"].clone()
        return out


def _reg_points(xyz: torch.Tensor, mode: Mode) -> torch.Tensor:
    if mode[0] == "linear":
        return xyz
    d = xyz.norm(dim=-1, keepdim=True)
    u = xyz / d.clamp_min(1e-8)
    return u * (torch.expm1(d) if mode[0] == "exp" else d.square())


def _reg_conf(x: torch.Tensor, mode: Mode) -> torch.Tensor:
    name, vmin, vmax = mode
    if name == "exp":
        return vmin + x.exp().clamp(max=vmax - vmin)
    return (vmax - vmin) * torch.sigmoid(x) + vmin


# ----------------------------------------------------------------------------------------------------- the network


@dataclass
class PairOutput:
    """Outputs for one view of a pair, all in view 1's camera. pts3d [B, H, W, 3], conf [B, H, W],
    desc [B, H, W, D], desc_conf [B, H, W]."""

    pts3d: torch.Tensor
    conf: torch.Tensor
    desc: torch.Tensor
    desc_conf: torch.Tensor


@dataclass
class Encoded:
    """Encoder output of a batch of images: tokens [B, N, C_enc], positions [B, N, 2], image size (H, W)."""

    feat: torch.Tensor
    pos: torch.Tensor
    hw: tuple[int, int]

    def __getitem__(self, idx) -> Encoded:
        return Encoded(self.feat[idx], self.pos[idx], self.hw)


class Mast3rNet(nn.Module):
    """AsymmetricMASt3R: shared encoder, decoder 1 (dec_blocks) and decoder 2 (dec_blocks2), head 1 and head 2."""

    def __init__(self, arch: Mast3rArchitecture = Mast3rArchitecture()):
        super().__init__()
        self.arch = arch
        a = arch
        self.rope = RoPE2D(a.rope_freq)
        self.patch_embed = PatchEmbed(a.patch_size, a.enc_embed_dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, a.dec_embed_dim))  # pre-training only; kept for the keys
        self.enc_blocks = nn.ModuleList([EncoderBlock(a.enc_embed_dim, a.enc_num_heads, a.mlp_ratio, self.rope)
                                         for _ in range(a.enc_depth)])
        self.enc_norm = nn.LayerNorm(a.enc_embed_dim, eps=1e-6)
        self.decoder_embed = nn.Linear(a.enc_embed_dim, a.dec_embed_dim)
        self.dec_blocks = nn.ModuleList([DecoderBlock(a.dec_embed_dim, a.dec_num_heads, a.mlp_ratio, self.rope,
                                                      a.norm_im2_in_dec) for _ in range(a.dec_depth)])
        self.dec_blocks2 = nn.ModuleList([DecoderBlock(a.dec_embed_dim, a.dec_num_heads, a.mlp_ratio, self.rope,
                                                       a.norm_im2_in_dec) for _ in range(a.dec_depth)])
        self.dec_norm = nn.LayerNorm(a.dec_embed_dim, eps=1e-6)
        self.downstream_head1 = CatMlpDptHead(a)
        self.downstream_head2 = CatMlpDptHead(a)

    @property
    def device(self) -> torch.device:
        return self.enc_norm.weight.device

    def encode(self, img: torch.Tensor) -> Encoded:
        """img [B, 3, H, W] in [-1, 1] (H, W multiples of the patch size) -> encoder tokens."""
        if img.ndim != 4 or img.shape[1] != 3:
            raise ValueError(f"images must be [B, 3, H, W], got {tuple(img.shape)}")
        p = self.arch.patch_size
        H, W = img.shape[-2:]
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {p}")
        x, pos = self.patch_embed(img.to(self.enc_norm.weight.dtype))
        for blk in self.enc_blocks:
            x = blk(x, pos)
        return Encoded(self.enc_norm(x), pos, (int(H), int(W)))

    def decode(self, e1: Encoded, e2: Encoded) -> tuple[PairOutput, PairOutput]:
        """Decode pairs (view 1 = e1[b], view 2 = e2[b]); both outputs are in view 1's camera."""
        if e1.hw != e2.hw or e1.feat.shape != e2.feat.shape:
            raise ValueError(f"paired views must have the same size, got {e1.hw} and {e2.hw}")
        f1, f2 = self.decoder_embed(e1.feat), self.decoder_embed(e2.feat)
        outs1, outs2 = [e1.feat], [e2.feat]
        for b1, b2 in zip(self.dec_blocks, self.dec_blocks2):
            f1, f2 = b1(f1, f2, e1.pos, e2.pos), b2(f2, f1, e2.pos, e1.pos)
            outs1.append(f1)
            outs2.append(f2)
        outs1[-1], outs2[-1] = self.dec_norm(outs1[-1]), self.dec_norm(outs2[-1])
        r1 = self.downstream_head1([t.float() for t in outs1], e1.hw)
        r2 = self.downstream_head2([t.float() for t in outs2], e2.hw)
        return PairOutput(**r1), PairOutput(**r2)

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> tuple[PairOutput, PairOutput]:
        """img1, img2 [B, 3, H, W] in [-1, 1] -> outputs of view 1 and view 2, both in view 1's camera."""
        if img1.shape != img2.shape:
            raise ValueError(f"paired images must have the same shape, got {tuple(img1.shape)} and {tuple(img2.shape)}")
        e = self.encode(torch.cat([img1, img2], 0))
        B = img1.shape[0]
        return self.decode(e[:B], e[B:])


# ----------------------------------------------------------------------------------------------------- checkpoints


def _check_state_dict(expected: dict[str, torch.Tensor], got: dict[str, Any], path: str) -> None:
    for k, v in expected.items():
        if k not in got:
            raise CheckpointMismatchError(f"{path}: missing key {k!r} (expected shape {tuple(v.shape)})")
        g = got[k]
        if not isinstance(g, torch.Tensor):
            raise CheckpointMismatchError(f"{path}: key {k!r} is not a tensor")
        if tuple(g.shape) != tuple(v.shape):
            raise CheckpointMismatchError(f"{path}: key {k!r} has shape {tuple(g.shape)}, expected {tuple(v.shape)}")
    for k in got:
        if k not in expected:
            raise CheckpointMismatchError(f"{path}: unexpected key {k!r}")


def _read_checkpoint(path: Path) -> dict[str, Any]:
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 -- refused pickle (an unexpected global) or a corrupt file
        raise ValueError(f"cannot read MASt3R checkpoint {path} with weights_only=True: {e}") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "args" not in ckpt:
        raise ValueError(f"{path} is not a MASt3R checkpoint (expected a dict with 'model' and 'args')")
    return ckpt


def load_mast3r(path: str | Path, device: str | torch.device = "cpu") -> Mast3rNet:
    """Load a MASt3R checkpoint (official format) with strict key and shape checks; returns the net in eval mode."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MASt3R checkpoint not found: {path}")
    ckpt = _read_checkpoint(path)
    args = ckpt["args"]
    model_str = args.model if isinstance(args, argparse.Namespace) else (args.get("model") if isinstance(args, dict)
                                                                          else None)
    if not isinstance(model_str, str):
        raise ValueError(f"{path}: checkpoint args carry no model string")  # noqa: TRY004
    arch = parse_model_string(model_str)
    with torch.device("meta"):
        shapes = Mast3rNet(arch).state_dict()
    state = ckpt["model"]
    if not isinstance(state, dict):
        raise ValueError(f"{path}: 'model' is not a state dict")  # noqa: TRY004
    # Older DUSt3R checkpoints have no second decoder and duplicate the first (as the reference loader does).
    if not any(k.startswith("dec_blocks2.") for k in state):
        state = dict(state)
        state.update({"dec_blocks2." + k[len("dec_blocks."):]: v for k, v in list(state.items())
                      if k.startswith("dec_blocks.")})
    _check_state_dict(shapes, state, str(path))
    net = Mast3rNet(arch)
    net.load_state_dict(state, strict=True)
    return net.to(device).eval()


def save_mast3r_checkpoint(net: Mast3rNet, path: str | Path) -> None:
    """Save in the official format: ``{'model': state_dict, 'args': Namespace(model=<constructor string>)}``."""
    torch.save({"model": net.state_dict(), "args": argparse.Namespace(model=net.arch.to_model_string())}, Path(path))


def architecture_dict(arch: Mast3rArchitecture) -> dict[str, Any]:
    """JSON-able description (inf written as strings)."""
    d = asdict(arch)
    return {k: ([("inf" if x == math.inf else "-inf" if x == -math.inf else x) for x in v]
                if isinstance(v, tuple) else v) for k, v in d.items()}

