"""The engine's closed sets of names, in one place: config fields, function arguments and CLI choices read them.

Dependency-free (``typing`` only) so that ``omgs --help`` can build its choices without importing pydantic or torch.
``names(Alias)`` gives the tuple of names of one alias.
"""

from __future__ import annotations

from typing import Literal, get_args

Frontend = Literal["classical", "mast3r"]
Renderer = Literal["auto", "torch", "gsplat"]
Device = Literal["auto", "cpu", "cuda"]
Align = Literal["sim3", "se3", "none"]
Segmenter = Literal["graph", "graph_depth", "sam"]
GraphColour = Literal["lab", "chromaticity"]
ScaleLevelSpacing = Literal["quantile", "log"]
Encoder = Literal["none", "clip", "siglip"]
ScaleMode = Literal["multi", "coarse", "fine"]


def names(alias: object) -> tuple[str, ...]:
    """The names of a ``Literal`` alias above, in their written order."""
    args = get_args(alias)
    if not args or not all(isinstance(a, str) for a in args):
        raise TypeError(f"not a Literal of names: {alias!r}")
    return args
