"""Dataset readers: TUM RGB-D, 7-Scenes, Replica (NICE-SLAM layout), ScanNet, image folders, video files and
procedural synthetic scenes, all behind :func:`open_dataset` and the :class:`Dataset` interface.

Spec strings: ``tum:PATH | 7scenes:PATH | replica:PATH | scannet:PATH | video:FILE | images:DIR | synthetic:SEED``;
synthetic takes options ``synthetic:3?frames=100&size=160x120&objects=6&stacked=2&aa=3&path=revisit`` (stacked:
small objects standing on others, as ``omgs synth --stacked``; aa: odd supersampling; path: ``arc``, or ``revisit``,
the arc walked out and back). A bare path is recognised by its content
(``rgb.txt`` -> TUM, a video extension -> video, a folder of images -> images).
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import parse_qsl

from .base import Dataset, RawFrame, parse_size

__all__ = ["LICENCES", "KINDS", "Dataset", "RawFrame", "open_dataset", "parse_size"]

# Terms under which the public datasets are distributed (summaries; read the originals before use).
LICENCES: dict[str, str] = {
    "tum": "TUM RGB-D: Creative Commons Attribution 4.0 (CC BY 4.0)",
    "7scenes": "Microsoft 7-Scenes: Microsoft Research licence, non-commercial research use",
    "replica": "Replica (Meta): Replica dataset research terms, non-commercial; NICE-SLAM renders follow them",
    "scannet": "ScanNet: ScanNet Terms of Use, non-commercial research, requires a signed agreement",
    "synthetic": "omgs synthetic scenes: generated locally, no third-party content",
}

KINDS = ("tum", "7scenes", "replica", "scannet", "video", "images", "synthetic")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


def _parse_synthetic(rest: str) -> dict:
    seed_text, _, query = rest.partition("?")
    try:
        opts: dict = {"seed": int(seed_text or 0)}
    except ValueError:
        raise ValueError(f"synthetic spec needs an integer seed, got {seed_text!r}") from None
    for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)):
        if key == "frames":
            opts["frames"] = int(value)
        elif key == "size":
            opts["width"], opts["height"] = parse_size(value)
        elif key == "objects":
            opts["n_objects"] = int(value)
        elif key == "aa":
            opts["supersample"] = int(value)
        elif key == "stacked":
            opts["n_stacked"] = int(value)
        elif key == "path":
            opts["path"] = value
        else:
            raise ValueError(f"unknown synthetic option {key!r} (frames, size, objects, stacked, aa, path)")
    return opts


def _guess_kind(path: Path) -> str:
    if path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS:
        return "video"
    if (path / "rgb.txt").is_file():
        return "tum"
    if (path / "traj.txt").is_file() and (path / "results").is_dir():
        return "replica"
    if (path / "color").is_dir() and (path / "pose").is_dir():
        return "scannet"
    if path.is_dir() and any(path.glob("frame-*.color.png")):
        return "7scenes"
    if path.is_dir():
        return "images"
    raise ValueError(f"cannot tell what kind of dataset {path} is; use a spec such as tum:{path}")


def open_dataset(spec: str, *, size: tuple[int, int] | None = None, max_frames: int | None = None, stride: int = 1,
                 undistort: bool = True) -> Dataset:
    """Open a dataset from a spec string. ``size=(W, H)`` resizes frames (intrinsics scaled accordingly).

    For ``synthetic:`` the ``size`` argument sets the render size (exact GT at that resolution), overriding the spec.
    """
    if not isinstance(spec, str) or not spec:
        raise ValueError("dataset spec must be a non-empty string such as tum:PATH or synthetic:0")
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames must be >= 1 (or None for all), got {max_frames}")
    kind, sep, rest = spec.partition(":")
    if not sep or kind not in KINDS:
        kind, rest = _guess_kind(Path(spec)), spec
    common = dict(size=size, max_frames=max_frames, stride=stride, undistort=undistort)
    if kind == "synthetic":
        from .synthetic import render_sequence

        opts = _parse_synthetic(rest)
        if size is not None:
            opts["width"], opts["height"] = int(size[0]), int(size[1])
        if max_frames is not None:  # render only the frames that will be used (the path does not depend on length)
            opts["frames"] = min(opts.get("frames", 60), (max_frames - 1) * stride + 1)
        return render_sequence(**opts).select(max_frames=max_frames, stride=stride)
    if not rest:
        raise ValueError(f"dataset spec {spec!r} needs a path after '{kind}:'")
    if kind == "tum":
        from .tum import TumDataset

        return TumDataset(rest, **common)
    if kind == "7scenes":
        from .sevenscenes import SevenScenesDataset

        return SevenScenesDataset(rest, **common)
    if kind == "replica":
        from .replica import ReplicaDataset

        return ReplicaDataset(rest, **common)
    if kind == "scannet":
        from .scannet import ScanNetDataset

        return ScanNetDataset(rest, **common)
    if kind == "images":
        from .images import ImageFolderDataset

        return ImageFolderDataset(rest, **common)
    from .video import VideoDataset

    return VideoDataset(rest, **common)
