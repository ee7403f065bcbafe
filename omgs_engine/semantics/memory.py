"""Language-embedded memory bank, its attention read-out and the language loss (OpenMonoGS-SLAM Sec. 3.3, 3.4 c).

- ``MemoryBank``: a bank M [M, D] of unit CLIP embeddings. A new embedding is appended when its cosine similarity to
  every entry is below tau_m (0.9): diverse but compact coverage of the semantic space.
  Bound and policy: the bank holds at most ``max_size`` entries. Once full, an embedding that would have been appended
  is instead merged into its nearest entry (count-weighted running mean, re-normalised), so nothing new is dropped and
  existing entries only drift towards what they already represent. Embeddings within tau_m of an entry leave the bank
  unchanged, as in the paper.
- ``MemoryReadout``: F_hat = softmax((W_proj F) M^T / T) M with a learned W_proj (D x d); with ``use_memory=False`` (the
  paper's "w/o memory" ablation) it is a plain learned linear decoder F_hat = W_proj F.
- ``language_loss``: L_lang = mean over sampled pixels of (1 - cos(F_hat, F_clip)) + ||F_hat - F_clip||^2.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class MemoryBank:
    """Bank of unit embeddings [M, D] with the tau_m append rule; see the module docstring for the size policy."""

    def __init__(self, dim: int, tau: float = 0.9, max_size: int = 4096):
        if dim < 1 or max_size < 1:
            raise ValueError(f"dim and max_size must be >= 1, got {dim}, {max_size}")
        if not -1.0 < tau <= 1.0:
            raise ValueError(f"tau must be in (-1, 1], got {tau}")
        self.dim, self.tau, self.max_size = int(dim), float(tau), int(max_size)
        self.entries = torch.zeros(0, self.dim)  # [M, D] unit rows
        self.counts = torch.zeros(0, dtype=torch.int64)  # [M] embeddings each entry stands for
        self.merged = 0  # embeddings merged because the bank was full

    def __len__(self) -> int:
        return self.entries.shape[0]

    def update(self, embeddings: Tensor) -> Tensor:
        """Offer embeddings [N, D] one by one (in order). Returns [N] bool: which were appended as new entries."""
        if embeddings.ndim != 2 or embeddings.shape[1] != self.dim:
            raise ValueError(f"embeddings must be [N, {self.dim}], got {tuple(embeddings.shape)}")
        emb = F.normalize(embeddings.detach().to(torch.float32).cpu(), dim=-1)
        appended = torch.zeros(len(emb), dtype=torch.bool)
        for i, e in enumerate(emb):
            if not torch.isfinite(e).all() or e.norm() < 0.5:
                continue
            if len(self) == 0:
                self._append(e)
                appended[i] = True
                continue
            cos = self.entries @ e  # [M]
            best = int(cos.argmax())
            if float(cos[best]) >= self.tau:
                continue  # already represented
            if len(self) < self.max_size:
                self._append(e)
                appended[i] = True
            else:
                c = float(self.counts[best])
                self.entries[best] = F.normalize(self.entries[best] * c + e, dim=0)
                self.counts[best] += 1
                self.merged += 1
        return appended

    def _append(self, e: Tensor) -> None:
        self.entries = torch.cat([self.entries, e[None]], dim=0)
        self.counts = torch.cat([self.counts, torch.ones(1, dtype=torch.int64)])

    def state_dict(self) -> dict[str, Tensor]:
        return {"entries": self.entries.clone(), "counts": self.counts.clone()}

    def save(self, path: str | Path) -> None:
        """Write the bank as safetensors (entries, counts; dim / tau / max_size / merged in the metadata)."""
        from safetensors.torch import save_file

        meta = {"dim": str(self.dim), "tau": repr(self.tau), "max_size": str(self.max_size), "merged": str(self.merged)}
        save_file({"entries": self.entries.contiguous(), "counts": self.counts.contiguous()}, str(path),
                  metadata={"omgs_memory_bank": json.dumps(meta)})

    @classmethod
    def load(cls, path: str | Path) -> MemoryBank:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get("omgs_memory_bank")
            if raw is None:
                raise ValueError(f"{path} is not an omgs memory bank (no omgs_memory_bank metadata)")
            meta = json.loads(raw)
            bank = cls(int(meta["dim"]), float(meta["tau"]), int(meta["max_size"]))
            bank.entries = f.get_tensor("entries").to(torch.float32)
            bank.counts = f.get_tensor("counts").to(torch.int64)
            bank.merged = int(meta.get("merged", 0))
        if bank.entries.ndim != 2 or bank.entries.shape[1] != bank.dim or len(bank.counts) != len(bank.entries):
            raise ValueError(f"{path}: inconsistent memory bank tensors {tuple(bank.entries.shape)}")
        return bank


class MemoryReadout(nn.Module):
    """F_hat = softmax((W_proj F) M^T / T) M, W_proj: d -> D (learned); or W_proj F when ``use_memory`` is False."""

    def __init__(self, feature_dim: int, embed_dim: int, temperature: float = 1.0, use_memory: bool = True):
        super().__init__()
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        self.proj = nn.Linear(feature_dim, embed_dim, bias=False)  # weight [D, d] = W_proj
        self.temperature = float(temperature)
        self.use_memory = bool(use_memory)

    def forward(self, features: Tensor, memory: Tensor | None) -> Tensor:
        """features [..., d] (rendered, normalised), memory [M, D] -> F_hat [..., D]."""
        q = self.proj(features)  # [..., D]
        if not self.use_memory:
            return q
        if memory is None or memory.shape[0] == 0:
            raise ValueError("the memory bank is empty: no keyframe embeddings have been added yet")
        mem = memory.to(q)
        attn = torch.softmax(q @ mem.T / self.temperature, dim=-1)  # [..., M]
        return attn @ mem


def language_loss(pred: Tensor, target: Tensor) -> Tensor:
    """L_lang = mean_p [(1 - cos(F_hat_p, F_clip_p)) + ||F_hat_p - F_clip_p||^2]. pred, target: [P, D] -> scalar."""
    if pred.shape != target.shape or pred.ndim != 2:
        raise ValueError(f"pred and target must both be [P, D], got {tuple(pred.shape)} {tuple(target.shape)}")
    if pred.shape[0] == 0:
        return pred.sum() * 0.0
    cos = F.cosine_similarity(pred, target, dim=-1, eps=1e-8)
    sq = ((pred - target) ** 2).sum(dim=-1)
    return ((1.0 - cos) + sq).mean()
