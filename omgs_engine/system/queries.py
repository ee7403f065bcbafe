"""The readers of a running system: renders, text / point queries and export, on a snapshot of the map.

Readers take a detached copy of the map under a short lock (:meth:`Readers.snapshot`) and never wait for tracking.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from ..camera import Intrinsics

RenderKind = Literal["rgb", "depth", "features", "relevancy"]


class TextQueryUnavailable(RuntimeError):
    """Raised for text queries / relevancy renders when no image-text model is configured."""


@dataclass
class QueryResult:
    """A 3D selection of Gaussians (and its mask on a view, when a view was given)."""

    count: int
    bbox_min: np.ndarray | None
    bbox_max: np.ndarray | None
    centroid: np.ndarray | None
    gaussian_indices: np.ndarray
    mask: np.ndarray | None = None  # [H, W] bool
    scores: np.ndarray | None = None  # [H, W] float relevancy / similarity, when a view was given

    def to_dict(self) -> dict:
        def arr(a):
            return None if a is None else [float(v) for v in a]

        return {"count": int(self.count), "bbox_min": arr(self.bbox_min), "bbox_max": arr(self.bbox_max),
                "centroid": arr(self.centroid)}


class Readers:
    """Render / query / export methods of :class:`~omgs_engine.system.SlamSystem` (mixed into it)."""

    def snapshot(self):
        """A detached copy of the map (and the semantic readout state) for readers."""
        from ..semantics.reader import SemanticReader

        with self._map_lock:
            gmap = self._gmap.snapshot()
            sem = SemanticReader(self._semantics) if self._semantics is not None else None
        return gmap, sem

    @property
    def num_gaussians(self) -> int:
        return len(self._gmap)

    def register(self, image: np.ndarray, T_wc: np.ndarray, intrinsics: Intrinsics, iterations: int = 30
                 ) -> tuple[np.ndarray, dict]:
        """A frame's pose registered to the map as it is now (photometric, the map fixed; see
        :meth:`omgs_engine.mapping.mapper.Mapper.register`): (T_wc, {"iterations", "loss_start", "loss_end"})."""
        T_wc = self._checked_pose(T_wc)
        with self._map_lock, self.timings.time("register"):
            return self._mapper.register(image, T_wc, intrinsics, iterations=iterations)

    def render(self, T_wc: np.ndarray, intrinsics: Intrinsics, output: RenderKind = "rgb",
               text: str | None = None) -> np.ndarray:
        """Render the map from a camera. rgb: uint8 [H,W,3]; depth: float32 [H,W] metres (0 = empty);
        features: uint8 [H,W,3] PCA colouring; relevancy: float32 [H,W] in [0, 1] for ``text``."""
        T_wc = self._checked_pose(T_wc)
        if output == "relevancy":
            if not text:
                raise ValueError("relevancy renders need a text")
            self._require_text()
        gmap, sem = self.snapshot()
        with torch.no_grad(), self.timings.time(f"render_{output}"):
            out = gmap.render(T_wc, intrinsics, features=output in ("features", "relevancy"))
            if output == "rgb":
                return (out.color.clamp(0, 1) * 255 + 0.5).byte().cpu().numpy()
            if output == "depth":
                a = out.alpha
                d = torch.where(a > 0.5, out.depth / a.clamp_min(1e-6), torch.zeros_like(a))
                answers = getattr(self, "_answers", None)  # a session in a device's world: its metres
                return d.float().cpu().numpy() * (1.0 if answers is None else answers.depth_scale())
            if output == "features":
                from ..semantics.reader import pca_colors

                return pca_colors(out.feature, gmap.features.detach(), out.alpha)
            try:
                return sem.relevancy_map(out.feature, text, out.alpha)
            except RuntimeError as exc:
                raise TextQueryUnavailable(str(exc)) from None

    def _checked_pose(self, T_wc) -> np.ndarray:
        """A view pose as float64 [4, 4] in the map's frame; ValueError unless it is a finite rigid (or similarity)
        transform. A session answered in a device's world takes views in that world (mapped here)."""
        from ..lie import is_valid_pose

        T_wc = np.asarray(T_wc, dtype=np.float64)
        if not is_valid_pose(T_wc):
            raise ValueError("T_wc must be a finite 4x4 rigid (or similarity) transform")
        answers = getattr(self, "_answers", None)
        return T_wc if answers is None else answers.from_world(T_wc)

    def _require_text(self) -> None:
        reason = self.text_query_unavailable_reason
        if reason is not None:
            raise TextQueryUnavailable(reason)

    def query_text(self, text: str, T_wc: np.ndarray | None = None,
                   intrinsics: Intrinsics | None = None) -> QueryResult:
        if not text or not text.strip():
            raise ValueError("query text is empty")
        self._require_text()
        if (T_wc is None) != (intrinsics is None):
            raise ValueError("a query view needs both T_wc and intrinsics")
        gmap, sem = self.snapshot()
        with torch.no_grad(), self.timings.time("query_text"):
            try:
                sel = sem.query_text(gmap, text, None if T_wc is None else self._checked_pose(T_wc), intrinsics)
            except RuntimeError as exc:
                raise TextQueryUnavailable(str(exc)) from None
        return self._result(sel)

    def text_labels(self, T_wc: np.ndarray, intrinsics: Intrinsics, texts: list[str]) -> np.ndarray:
        """Open-set segmentation of a view: int32 [H, W] index into ``texts`` of each rendered pixel's most relevant
        prompt (LERF relevancy of its read-out), -1 where the map does not cover the pixel (alpha <= 0.5)."""
        if not texts or any(not t or not t.strip() for t in texts):
            raise ValueError("text labels need a non-empty list of non-empty prompts")
        T_wc = self._checked_pose(T_wc)
        self._require_text()
        gmap, sem = self.snapshot()
        with torch.no_grad(), self.timings.time("text_labels"):
            out = gmap.render(T_wc, intrinsics, features=True)
            try:
                return sem.text_labels(out.feature, list(texts), out.alpha)
            except RuntimeError as exc:
                raise TextQueryUnavailable(str(exc)) from None

    def query_point(self, T_wc: np.ndarray, intrinsics: Intrinsics, x: int, y: int, scale: int) -> QueryResult:
        if not (0 <= x < intrinsics.width and 0 <= y < intrinsics.height):
            raise ValueError(f"pixel ({x}, {y}) outside the {intrinsics.width}x{intrinsics.height} view")
        if not 0 <= scale < self.cfg.semantics.scale_levels:
            raise ValueError(f"scale must be in [0, {self.cfg.semantics.scale_levels - 1}], got {scale}")
        if self._semantics is None:
            raise ValueError("semantics are disabled in this session's config")
        gmap, sem = self.snapshot()
        with torch.no_grad(), self.timings.time("query_point"):
            return self._result(sem.query_point(gmap, self._checked_pose(T_wc), intrinsics, x, y, scale))

    @staticmethod
    def _result(sel) -> QueryResult:
        return QueryResult(len(sel.indices), sel.box_min, sel.box_max, sel.centroid, sel.indices, sel.mask, sel.scores)

    def export_ply(self, path: str | Path) -> None:
        from ..export.ply import write_ply

        gmap, _ = self.snapshot()
        write_ply(gmap, path)
