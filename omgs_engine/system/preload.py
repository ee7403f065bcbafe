"""Warm-up imports before the first frame (see :func:`preload`)."""

from __future__ import annotations

import importlib

import torch

from ..config import OmgsConfig

_preloaded: set[str] = set()


def preload(cfg: OmgsConfig) -> None:
    """Import, once per process, what the workers would otherwise import in the middle of a stream.

    Imports run Python module code while holding the GIL: torch.optim's first step alone imports torch._dynamo
    (sympy and inductor included, ~1 s), the graph segmenter pulls in scikit-image and SciPy. Left to the first
    mapping iteration and the first semantic keyframe they stalled the tracking thread for 100-250 ms, two to three
    seconds into a live stream (measured: the worst pose latencies of a run). Here they happen before the first frame.
    """
    wanted = {f"frontend:{cfg.tracking.frontend}", "optim"}
    if cfg.semantics.enabled:
        wanted.add(f"segmenter:{cfg.semantics.segmenter}")
    for item in sorted(wanted - _preloaded):
        if item == "optim":
            p = torch.zeros(1, requires_grad=True)
            opt = torch.optim.Adam([p], lr=1e-3)
            p.sum().backward()
            opt.step()  # its first step imports torch._dynamo
        elif item == "frontend:classical":
            from ..tracking.classical import frontend  # noqa: F401

            try:
                import threadpoolctl  # noqa: F401
            except ImportError:
                pass
        elif item in ("segmenter:graph", "segmenter:graph_depth"):
            for name in ("scipy.linalg", "skimage.color", "skimage.exposure", "skimage.measure",
                         "skimage.segmentation"):
                importlib.import_module(name)
        _preloaded.add(item)
