"""Image-text encoders: masked-region image embeddings and text embeddings in one space, both L2-normalised.

``ClipEncoder`` and ``SiglipEncoder`` load a transformers model and its tokenizer from a local folder (never a
download). Region crops: each mask's bounding box (with a small margin) is cut out, pixels outside the mask are set to
the normalisation mean (zero after normalising), the crop is padded to a square and resized to the model's input size
- the masked-crop recipe of LERF / LangSplat style pipelines. With no encoder configured, ``load_encoder`` answers
None and a sentence saying why; text queries then fail with that sentence.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .segmenters import check_image

CLIP_MEAN, CLIP_STD = (0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)


@runtime_checkable
class ImageTextEncoder(Protocol):
    """Joint image-text embedding model. ``dim`` is D."""

    name: str
    dim: int

    def encode_image_regions(self, image: np.ndarray, masks: np.ndarray) -> Tensor:
        """image [H, W, 3] uint8, masks [N, H, W] bool -> [N, D] unit embeddings of the masked regions."""
        ...

    def encode_text(self, texts: list[str]) -> Tensor:
        """texts (T strings) -> [T, D] unit embeddings."""
        ...


def region_crops(image: np.ndarray, masks: np.ndarray, size: int, mean: tuple[float, float, float],
                 margin: float = 0.1) -> Tensor:
    """Masked, square-padded crops [N, 3, size, size] float in [0, 1] (outside the mask: ``mean``)."""
    check_image(image)
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3 or masks.shape[1:] != image.shape[:2]:
        raise ValueError(f"masks must be [N, H, W] matching the image {image.shape[:2]}, got {masks.shape}")
    h, w = image.shape[:2]
    img = torch.from_numpy(image).permute(2, 0, 1).to(torch.float32) / 255.0  # [3, H, W]
    fill = torch.tensor(mean, dtype=torch.float32)[:, None, None]
    crops = []
    for m in masks:
        ys, xs = np.nonzero(m)
        if len(ys) == 0:
            crops.append(fill.expand(3, size, size).clone())
            continue
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        my, mx = int((y1 - y0) * margin), int((x1 - x0) * margin)
        y0, y1, x0, x1 = max(0, y0 - my), min(h, y1 + my), max(0, x0 - mx), min(w, x1 + mx)
        mt = torch.from_numpy(m[y0:y1, x0:x1])
        crop = torch.where(mt[None], img[:, y0:y1, x0:x1], fill)
        ch, cw = crop.shape[1:]
        side = max(ch, cw)
        canvas = fill.expand(3, side, side).clone()
        oy, ox = (side - ch) // 2, (side - cw) // 2
        canvas[:, oy:oy + ch, ox:ox + cw] = crop
        crops.append(F.interpolate(canvas[None], size=(size, size), mode="bilinear", align_corners=False,
                                   antialias=True)[0])
    if not crops:
        return torch.zeros(0, 3, size, size)
    return torch.stack(crops)


def _pooled(out) -> Tensor:
    """get_*_features answers a tensor (transformers 4) or an output whose pooler_output is projected (5)."""
    return out if isinstance(out, Tensor) else out.pooler_output


class _HFEncoder:
    """Shared loading and batching for CLIP-like transformers models."""

    name = "hf"
    model_cls: str = ""
    default_mean, default_std = CLIP_MEAN, CLIP_STD
    text_padding: bool | str = True

    def __init__(self, path: str | Path, device: str | torch.device = "cpu", batch_size: int = 32,
                 text_template: str = "{}"):
        import transformers
        from transformers import AutoTokenizer

        p = Path(path).expanduser()
        if not (p / "config.json").is_file():
            raise FileNotFoundError(f"no {self.name} model at {p} (expected a transformers folder with config.json)")
        self.path, self.device = p, torch.device(device)
        self.model = getattr(transformers, self.model_cls).from_pretrained(str(p)).to(self.device).eval()
        self.tokenizer = AutoTokenizer.from_pretrained(str(p))
        vision = self.model.config.vision_config
        self.image_size = int(vision.image_size)
        self.mean, self.std = self.default_mean, self.default_std
        pre = p / "preprocessor_config.json"
        if pre.is_file():
            meta = json.loads(pre.read_text())
            self.mean = tuple(meta.get("image_mean", self.mean))
            self.std = tuple(meta.get("image_std", self.std))
        self.dim = int(self.model.config.projection_dim) if hasattr(self.model.config, "projection_dim") \
            else int(self.model.config.text_config.hidden_size)
        self.batch_size, self.text_template = int(batch_size), text_template

    @torch.no_grad()
    def encode_image_regions(self, image: np.ndarray, masks: np.ndarray) -> Tensor:
        crops = region_crops(image, masks, self.image_size, self.mean)
        mean = torch.tensor(self.mean)[None, :, None, None]
        std = torch.tensor(self.std)[None, :, None, None]
        out = []
        for i in range(0, len(crops), self.batch_size):
            px = ((crops[i:i + self.batch_size] - mean) / std).to(self.device)
            out.append(_pooled(self.model.get_image_features(pixel_values=px)).float().cpu())
        if not out:
            return torch.zeros(0, self.dim)
        return F.normalize(torch.cat(out), dim=-1)

    @torch.no_grad()
    def encode_text(self, texts: list[str]) -> Tensor:
        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
            raise ValueError("texts must be a list of strings")
        if not texts:
            return torch.zeros(0, self.dim)
        tok = self.tokenizer([self.text_template.format(t) for t in texts], padding=self.text_padding,
                             truncation=True, return_tensors="pt")
        kwargs = {"input_ids": tok["input_ids"].to(self.device)}
        if "attention_mask" in tok and self.model_cls == "CLIPModel":
            kwargs["attention_mask"] = tok["attention_mask"].to(self.device)
        return F.normalize(_pooled(self.model.get_text_features(**kwargs)).float().cpu(), dim=-1)


class ClipEncoder(_HFEncoder):
    """CLIP (transformers ``CLIPModel`` + its tokenizer) from a local folder."""

    name = "clip"
    model_cls = "CLIPModel"


class SiglipEncoder(_HFEncoder):
    """SigLIP (transformers ``SiglipModel`` + its tokenizer) from a local folder; text padded to max length, as
    SigLIP was trained."""

    name = "siglip"
    model_cls = "SiglipModel"
    default_mean, default_std = SIGLIP_MEAN, SIGLIP_STD
    text_padding = "max_length"


def load_encoder(cfg, weights_root: Path | None = None,
                 device: str | torch.device = "cpu") -> tuple[ImageTextEncoder | None, str]:
    """(encoder, reason) for a SemanticsConfig: the encoder it names, or None and a sentence saying why there is none.

    Relative ``encoder_path`` values are resolved against ``weights_root``. A configured path that does not hold a
    model raises FileNotFoundError: a misconfiguration is an error, not a silent fallback.
    """
    if cfg.encoder == "none":
        return None, ("no image-text encoder configured (semantics.encoder='none'): text queries need a CLIP or SigLIP "
                      "model; set semantics.encoder and semantics.encoder_path to a local transformers folder")
    if not cfg.encoder_path:
        return None, f"semantics.encoder={cfg.encoder!r} but semantics.encoder_path is not set"
    path = Path(cfg.encoder_path).expanduser()
    if not path.is_absolute() and weights_root is not None:
        path = Path(weights_root).expanduser() / path
    cls = {"clip": ClipEncoder, "siglip": SiglipEncoder}.get(cfg.encoder)
    if cls is None:
        raise ValueError(f"unknown encoder {cfg.encoder!r}")
    return cls(path, device=device), f"{cfg.encoder} from {path}"
