"""SemanticModule: the open-set semantic branch as one extra loss of the mapper.

Per keyframe (``add_keyframe``): masks from the segmenter, their 3D sizes from the keyframe depth, masked-region
embeddings from the image-text encoder (the language targets), and memory-bank updates. Per rendered keyframe view
(``__call__``, the mapper's ExtraLoss interface): with F the rendered feature, L2-normalised per pixel,

    L = w_corr L_corr + w_lang L_lang (+ w_ce L_ce with the optional closed-set head)

- L_corr over |P| pixels sampled among those covered by a mask, Corr_m at the S scale levels (``scale_mode``: all
  levels, only the coarsest, or only the finest), Corr_f(s) on the scale-gated feature g_s * F (``ScaleGates``,
  learned with the read-out; ``scale_gates`` off: the paper's <F_p1, F_p2> on the same F at every level);
- L_lang over pixels sampled in each mask that has an embedding, F_hat = read-out of the ungated F through the
  memory bank (or the plain linear decoder when ``use_memory`` is off). The paper reads CLIP out of F itself, and
  the language target is one per mask whatever its scale, so it belongs to no level; text queries decode the same
  ungated F. Point queries at level s compare gated features g_s * F (SAGA's scale-conditioned segmentation);
- L_ce: cross-entropy of a linear head on F against GT labels (closed-set protocol, only when labels were given).

Mapping frames (no masks) and keyframes without masks contribute zero. Masks are kept at the segmentation resolution
and resampled (nearest) to each view's ``intrinsics.width x height`` on first use.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..camera import Intrinsics, resize_image
from .contrastive import ScaleGates, contrastive_loss_masks
from .encoders import ImageTextEncoder
from .memory import MemoryBank, MemoryReadout, language_loss
from .query import Selection, label_by_text, point_query, relevancy, relevancy_maps, relevancy_mask, selection_from_mask
from .scales import mask_sizes, scale_levels
from .segmenters import GraphSegmenter, Segmenter

#: keyframes whose masks stay cached at the mapping resolution, about 4 MB each at 160x120 (the mapping window holds
#: mapping.window_keyframes, 8, and a few older ones); another keyframe's are made again when a view of it is drawn
#: (18 ms for 150 masks at 160x120), so a long session's memory no longer grows by this cache per keyframe
CACHED_KEYFRAMES = 32


class KeyframeSemantics:
    """What one keyframe contributes. masks [N, h, w] bool at the segmentation resolution, sizes [N] (3D, world
    units), embeddings [N, D] unit rows (zero rows: no target) or None, labels [h, w] int (-1 unlabelled) or None.

    The masks are kept bit-packed (8x smaller: they were the largest thing a session held per keyframe, about 3 MB
    at 160x120) and unpacked by :attr:`masks` and by :meth:`at`, whose result at the mapping resolution is cached
    until :meth:`drop_cache` (the module keeps the caches of the keyframes used last only)."""

    def __init__(self, id: int, masks: np.ndarray, sizes: np.ndarray, embeddings: Tensor | None,
                 labels: np.ndarray | None):
        masks = np.asarray(masks, dtype=bool)
        if masks.ndim != 3:
            raise ValueError(f"masks must be [N, h, w], got {masks.shape}")
        self.id, self.sizes, self.embeddings, self.labels = id, sizes, embeddings, labels
        self.mask_shape: tuple[int, int, int] = masks.shape
        self._packed = np.packbits(masks.reshape(len(masks), -1), axis=1)
        self._cache: dict = {}

    def __len__(self) -> int:
        """The number of masks."""
        return self.mask_shape[0]

    @property
    def masks(self) -> np.ndarray:
        n, h, w = self.mask_shape
        return np.unpackbits(self._packed, axis=1, count=h * w).reshape(n, h, w).astype(bool)

    def drop_cache(self) -> None:
        self._cache = {}

    def at(self, width: int, height: int, device: torch.device) -> dict[str, Tensor]:
        """Masks as [N, height*width] bool, the covered-pixel index [K], labels [height*width] on ``device``."""
        key = (width, height, str(device))
        if key not in self._cache:
            n, h, w = self.mask_shape
            ys = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
            xs = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
            m = self.masks[:, ys[:, None], xs[None, :]].reshape(n, -1)
            flat = torch.from_numpy(m).to(device)
            counts = flat.sum(1)  # [N]
            pixel_lists = torch.nonzero(flat)[:, 1]  # [sum counts] pixel indices of mask 0, then mask 1, ...
            starts = torch.cumsum(counts, 0) - counts
            entry = {"masks": flat, "covered": torch.nonzero(flat.any(0)).flatten(), "counts": counts,
                     "starts": starts, "pixel_lists": pixel_lists,
                     "sizes": torch.from_numpy(self.sizes).to(device)}
            if self.labels is not None:
                entry["labels"] = torch.from_numpy(self.labels[ys[:, None], xs[None, :]].reshape(-1)).long().to(device)
            self._cache = {key: entry}  # one resolution at a time
        return self._cache[key]


class SemanticModule:
    """Segmenter + encoder + memory bank + read-out; an ExtraLoss for the mapper. See the module docstring.

    cfg: SemanticsConfig. encoder None: no language (L_lang off, text queries raise with ``encoder_reason``).
    """

    name = "semantics"

    def __init__(self, cfg, segmenter: Segmenter | None = None, encoder: ImageTextEncoder | None = None,
                 encoder_reason: str = "", device: str | torch.device = "cpu", seed: int = 0):
        self.cfg = cfg
        self.segmenter = segmenter if segmenter is not None else GraphSegmenter()
        self.encoder = encoder
        self.encoder_reason = encoder_reason or ("no image-text encoder" if encoder is None else encoder.name)
        self.device = torch.device(device)
        self.lr = float(cfg.head_lr)
        self.keyframes: dict[int, KeyframeSemantics] = {}
        self._cached: OrderedDict[int, KeyframeSemantics] = OrderedDict()  # keyframes whose at() cache is kept
        self.levels: np.ndarray | None = None
        self._gen = torch.Generator(device="cpu").manual_seed(seed)
        d = cfg.feature_dim
        self.bank: MemoryBank | None = None
        self.readout: MemoryReadout | None = None
        if encoder is not None:
            self.bank = MemoryBank(encoder.dim, cfg.memory_tau, cfg.memory_max)
            torch.manual_seed(seed)
            self.readout = MemoryReadout(d, encoder.dim, cfg.readout_temperature, cfg.use_memory).to(self.device)
        self.closed_head = nn.Linear(d, cfg.closed_set_classes).to(self.device) if cfg.closed_set_classes > 0 else None
        self.gates = (ScaleGates(cfg.scale_levels, d, cfg.scale_gate_prior).to(self.device) if cfg.scale_gates
                      else None)
        if self.gates is not None and not cfg.scale_gate_learned:
            self.gates.requires_grad_(False)
        self.last_terms: dict[str, float] = {}

    # ---------------------------------------------------------------------------------------------- keyframes
    def add_keyframe(self, kf_id: int, image: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics,
                     labels: np.ndarray | None = None, world_scale: float = 1.0,
                     instances: np.ndarray | None = None) -> KeyframeSemantics:
        """:meth:`prepare_keyframe` then :meth:`commit_keyframe` (see there)."""
        return self.commit_keyframe(self.prepare_keyframe(kf_id, image, depth, intrinsics, labels, world_scale,
                                                          instances))

    def prepare_keyframe(self, kf_id: int, image: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics,
                         labels: np.ndarray | None = None, world_scale: float = 1.0,
                         instances: np.ndarray | None = None) -> KeyframeSemantics:
        """Segment, lift, embed one keyframe, without changing the module (the heavy part: the system runs it
        outside its map lock; :meth:`commit_keyframe` then stores it). image [H, W, 3] uint8; depth [H, W] (0 = no point) in the keyframe's
        camera units, times ``world_scale`` (the Sim(3) scale of T_wc) for world sizes; labels [H, W] GT class ids
        for the closed-set head and the oracle encoder (-1 unlabelled); instances [H, W] GT instance ids, read only by
        the oracle encoder (its part-crop model)."""
        h, w = image.shape[:2]
        if depth.shape != (h, w):
            raise ValueError(f"depth {depth.shape} does not match the image {(h, w)}")
        if (intrinsics.width, intrinsics.height) != (w, h):
            raise ValueError(f"intrinsics are {intrinsics.width}x{intrinsics.height}, the image {w}x{h}")
        if isinstance(self.segmenter, GraphSegmenter) and max(h, w) > self.cfg.graph_max_side:
            k = intrinsics.fit_long_side(self.cfg.graph_max_side)
            image = resize_image(image, k.width, k.height, "area")
            depth = resize_image(depth.astype(np.float32), k.width, k.height, "nearest")
            labels = None if labels is None else resize_image(labels.astype(np.int32), k.width, k.height, "nearest")
            if instances is not None:
                instances = resize_image(instances.astype(np.int32), k.width, k.height, "nearest")
            intrinsics = k
        if getattr(self.segmenter, "uses_depth", False):
            masks, _ = self.segmenter(image, depth=depth, intrinsics=intrinsics)
        else:
            masks, _ = self.segmenter(image)
        sizes = mask_sizes(masks, depth, intrinsics) * float(world_scale)
        ok = np.isfinite(sizes)
        masks, sizes = masks[ok], sizes[ok]
        embeddings = None
        if self.encoder is not None and len(masks):
            if hasattr(self.encoder, "set_labels"):  # the evaluation oracle reads the GT labels of this image
                if labels is None:
                    raise ValueError("the oracle encoder needs the keyframe's GT labels")
                if instances is None:
                    self.encoder.set_labels(labels)
                else:
                    self.encoder.set_labels(labels, instances)
            embeddings = self.encoder.encode_image_regions(image, masks).to(torch.float32)
        gt = None if labels is None else labels.astype(np.int64)
        return KeyframeSemantics(int(kf_id), masks, sizes, embeddings, gt)

    def commit_keyframe(self, ks: KeyframeSemantics) -> KeyframeSemantics:
        """Store a prepared keyframe: memory-bank update with its embeddings, scale levels from all mask sizes."""
        if ks.embeddings is not None and self.cfg.use_memory and self.bank is not None:
            self.bank.update(ks.embeddings)
        self.keyframes[int(ks.id)] = ks
        all_sizes = np.concatenate([k.sizes for k in self.keyframes.values()])
        if all_sizes.size:
            self.levels = scale_levels(all_sizes, self.cfg.scale_levels, self.cfg.scale_level_spacing)
        return ks

    def add_keyframe_from(self, kf, labels: np.ndarray | None = None,
                          instances: np.ndarray | None = None) -> KeyframeSemantics:
        """From a tracking Keyframe: depth = z of its pointmap where confidence > 0, scale from its T_wc."""
        return self.commit_keyframe(self.prepare_keyframe_from(kf, labels, instances))

    def prepare_keyframe_from(self, kf, labels: np.ndarray | None = None,
                              instances: np.ndarray | None = None) -> KeyframeSemantics:
        """:meth:`prepare_keyframe` for a tracking Keyframe."""
        depth = np.where(kf.confidence > 0, kf.points[..., 2], 0.0).astype(np.float32)
        scale = float(np.cbrt(abs(np.linalg.det(np.asarray(kf.T_wc)[:3, :3]))))
        return self.prepare_keyframe(kf.id, kf.image, depth, kf.intrinsics, labels, world_scale=scale,
                                     instances=instances)

    def active_level_indices(self) -> list[int]:
        """Indices (0 = finest) of the levels L_corr uses under ``scale_mode``."""
        if self.levels is None:
            return []
        if self.cfg.scale_mode == "coarse":
            return [len(self.levels) - 1]
        if self.cfg.scale_mode == "fine":
            return [0]
        return list(range(len(self.levels)))

    def active_levels(self) -> list[float]:
        return [float(self.levels[k]) for k in self.active_level_indices()]

    def gate(self, level: int) -> Tensor | None:
        """g_s [d] of a level (0 = finest), or None without scale gates."""
        return None if self.gates is None else self.gates(int(level))

    def gated(self, features: Tensor, level: int) -> Tensor:
        """g_s * F for features [..., d] (unchanged without scale gates); normalise afterwards."""
        g = self.gate(level)
        return features if g is None else features * g.to(features)

    # ------------------------------------------------------------------------------------------- the extra loss
    def parameters(self) -> Iterable[nn.Parameter]:
        params: list[nn.Parameter] = []
        if self.readout is not None:
            params += list(self.readout.parameters())
        if self.closed_head is not None:
            params += list(self.closed_head.parameters())
        if self.gates is not None and self.cfg.scale_gate_learned:
            params += list(self.gates.parameters())
        return params

    def memory(self) -> Tensor | None:
        return None if self.bank is None else self.bank.entries.to(self.device)

    def decode(self, features: Tensor) -> Tensor:
        """F_hat [..., D] of raw features [..., d] (rendered or per-Gaussian; normalised here)."""
        if self.readout is None:
            raise RuntimeError(f"text features are unavailable: {self.encoder_reason}")
        return self.readout(F.normalize(features, dim=-1, eps=1e-8), self.memory())

    def __call__(self, out, view, gmap=None) -> Tensor:
        terms = self.loss_terms(out, view)
        cfg = self.cfg
        total = out.color.new_zeros(())
        if "corr" in terms:
            total = total + cfg.weight_corr * terms["corr"]
        if "lang" in terms:
            total = total + cfg.weight_lang * terms["lang"]
        if "ce" in terms:
            total = total + cfg.weight_closed_set * terms["ce"]
        self.last_terms = {k: float(v.detach()) for k, v in terms.items()}
        return total

    def loss_terms(self, out, view) -> dict[str, Tensor]:
        """Unweighted terms {corr, lang, ce} that apply to this view (none for mapping frames)."""
        if getattr(view, "kind", "keyframe") != "keyframe" or out.feature is None:
            return {}
        ks = self.keyframes.get(int(view.id))
        if ks is None or len(ks) == 0:
            return {}
        h, w, d = out.feature.shape
        dev = out.feature.device
        data = ks.at(w, h, dev)
        self._cached[ks.id] = ks  # the caches at the mapping resolution: of the keyframes used last only
        self._cached.move_to_end(ks.id)
        while len(self._cached) > CACHED_KEYFRAMES:
            self._cached.popitem(last=False)[1].drop_cache()
        feat = out.feature.reshape(-1, d)
        cfg = self.cfg
        terms: dict[str, Tensor] = {}
        covered = data["covered"]
        if len(covered) == 0:
            return terms
        n_sample = min(cfg.sample_pixels, len(covered))
        pick = covered[torch.randperm(len(covered), generator=self._gen)[:n_sample].to(dev)]
        if cfg.use_contrastive:
            idx = self.active_level_indices()
            membership = data["masks"][:, pick].T  # [P, N]
            terms["corr"] = contrastive_loss_masks(feat[pick], membership, data["sizes"], self.active_levels(),
                                                   [self.gate(k) for k in idx])
        if cfg.use_regression and self.readout is not None and ks.embeddings is not None:
            emb = ks.embeddings.to(dev)
            has_target = (emb.norm(dim=-1) > 0.5) & (data["counts"] > 0)
            idx = torch.nonzero(has_target).flatten()
            if len(idx):
                per_mask = max(1, cfg.sample_pixels // len(idx))
                u = torch.rand(len(idx), per_mask, generator=self._gen).to(dev)  # uniform pixels inside each mask
                offs = (u * data["counts"][idx, None]).long().clamp_max(data["counts"][idx, None] - 1)
                px = data["pixel_lists"][data["starts"][idx, None] + offs]  # [M, per_mask]
                pred = self.decode(feat[px.reshape(-1)])
                target = emb[idx].repeat_interleave(per_mask, dim=0)
                terms["lang"] = language_loss(pred, target)
        if self.closed_head is not None and "labels" in data:
            lab = data["labels"][pick]
            ok = lab >= 0
            if ok.any():
                logits = self.closed_head(F.normalize(feat[pick][ok], dim=-1, eps=1e-8))
                terms["ce"] = F.cross_entropy(logits, lab[ok])
        return terms

    # ---------------------------------------------------------------------------------------------- queries
    def text_embeddings(self, texts: list[str]) -> tuple[Tensor, Tensor]:
        """(texts [T, D], canonical negatives [K, D]); raises with the reason when there is no encoder."""
        if self.encoder is None:
            raise RuntimeError(f"text queries are unavailable: {self.encoder_reason}")
        return (self.encoder.encode_text(list(texts)).to(self.device),
                self.encoder.encode_text(list(self.cfg.relevancy_negatives)).to(self.device))

    @torch.no_grad()
    def text_relevancy(self, feature_map: Tensor, texts: list[str]) -> Tensor:
        """LERF relevancy [T, H, W] of a rendered feature map [H, W, d] to each text."""
        q, neg = self.text_embeddings(texts)
        return relevancy_maps(self.decode(feature_map), q, neg)

    @torch.no_grad()
    def text_labels(self, feature_map: Tensor, texts: list[str], threshold: float | None = None) -> Tensor:
        """Per-pixel index into ``texts`` [H, W] (argmax relevancy; -1 below ``threshold`` when given)."""
        q, neg = self.text_embeddings(texts)
        return label_by_text(self.decode(feature_map), q, neg, threshold)

    @torch.no_grad()
    def text_selection(self, features: Tensor, means: Tensor, text: str, threshold: float | None = None) -> Selection:
        """3D selection for a text: Gaussians (features [N, d], means [N, 3]) whose own read-out relevancy passes
        :func:`~.query.relevancy_mask` at ``threshold`` (default ``relevancy_threshold``); scores are relevancies."""
        q, neg = self.text_embeddings([text])
        rel = relevancy(self.decode(features), q[0], neg)
        thr = self.cfg.relevancy_threshold if threshold is None else float(threshold)
        return selection_from_mask(means, relevancy_mask(rel, thr), rel)

    @torch.no_grad()
    def text_mask(self, feature_map: Tensor, text: str, threshold: float | None = None) -> Tensor:
        """2D mask [H, W] of a text on a rendered feature map [H, W, d] (same rule as ``text_selection``)."""
        rel = self.text_relevancy(feature_map, [text])[0]
        return relevancy_mask(rel, self.cfg.relevancy_threshold if threshold is None else float(threshold))

    @torch.no_grad()
    def point_selection(self, feature_map: Tensor, x: int, y: int, level: int, features: Tensor,
                        means: Tensor) -> tuple[Selection, Tensor]:
        """Point query (no language model): pixel (x, y) of a rendered feature map [H, W, d] at a scale level
        (0 = finest .. S-1 = coarsest) -> (3D selection of matching Gaussians, 2D mask [H, W] on that view). The
        features are compared through that level's gate g_s (as L_corr trained them) with that level's threshold."""
        finest, coarsest = self.cfg.point_query_thresholds
        if not 0 <= int(level) < self.cfg.scale_levels:
            raise ValueError(f"scale level must be in [0, {self.cfg.scale_levels - 1}], got {level}")
        return point_query(self.gated(feature_map, level), x, y, self.gated(features, level), means, level,
                           self.cfg.scale_levels, finest, coarsest)

    @torch.no_grad()
    def closed_set_labels(self, feature_map: Tensor) -> Tensor:
        if self.closed_head is None:
            raise RuntimeError("no closed-set head (semantics.closed_set_classes = 0)")
        return self.closed_head(F.normalize(feature_map, dim=-1, eps=1e-8)).argmax(-1)

    def status(self) -> dict:
        return {"segmenter": self.segmenter.name, "encoder": None if self.encoder is None else self.encoder.name,
                "encoder_reason": self.encoder_reason, "keyframes": len(self.keyframes),
                "memory_entries": 0 if self.bank is None else len(self.bank),
                "levels": None if self.levels is None else [float(s) for s in self.levels], **self.last_terms}

    # ------------------------------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """Tensors and JSON-able values only: memory bank, read-out / head weights, scale gate logits, scale levels."""
        sd: dict = {"levels": None if self.levels is None else torch.from_numpy(np.asarray(self.levels))}
        if self.bank is not None:
            sd["bank"] = self.bank.state_dict()
        if self.readout is not None:
            sd["readout"] = {k: v.detach().cpu() for k, v in self.readout.state_dict().items()}
        if self.closed_head is not None:
            sd["closed_head"] = {k: v.detach().cpu() for k, v in self.closed_head.state_dict().items()}
        if self.gates is not None:
            sd["gate_logits"] = self.gates.logits.detach().cpu().clone()
        return sd

    def load_state_dict(self, sd: dict) -> None:
        if sd.get("levels") is not None:
            self.levels = np.asarray(sd["levels"], dtype=np.float64)
        if "bank" in sd:
            if self.bank is None:
                raise ValueError("state has a memory bank but this module has no encoder")
            self.bank.entries = sd["bank"]["entries"].to(torch.float32)
            self.bank.counts = sd["bank"]["counts"].to(torch.int64)
        if "readout" in sd and self.readout is not None:
            self.readout.load_state_dict(sd["readout"])
        if "closed_head" in sd and self.closed_head is not None:
            self.closed_head.load_state_dict(sd["closed_head"])
        if "gate_logits" in sd and self.gates is not None:  # a state without gates keeps the block prior
            logits = torch.as_tensor(sd["gate_logits"])
            if logits.shape != self.gates.logits.shape:
                raise ValueError(f"state has scale gates {tuple(logits.shape)}, this module "
                                 f"{tuple(self.gates.logits.shape)} (scale_levels x feature_dim)")
            with torch.no_grad():  # in place: an optimiser may hold the parameter
                self.gates.logits.copy_(logits.to(self.gates.logits))
