"""The scene of a seed: room, labelled primitives (optionally stacked on others), their solid textures and the light."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

CLASS_NAMES: list[str] = ["floor", "wall", "ceiling", "chair", "table", "lamp", "sofa", "cabinet", "box", "ball",
                          "bin", "stool", "vase", "plant"]
_CLS = {n: i for i, n in enumerate(CLASS_NAMES)}
FIRST_OBJECT_ID = 6  # instance ids below are the room's surfaces (floor, ceiling, four walls)
PART_STRIDE = 8  # part id = PART_STRIDE * instance + face (see render_view)

# (class, shape, half-extents ranges (x, y, z) for boxes / (radius, -, half-height) for cylinders / (radius,) spheres)
_TEMPLATES: list[tuple[str, str, tuple[tuple[float, float], ...]]] = [
    ("table", "box", ((0.35, 0.5), (0.25, 0.35), (0.33, 0.4))),
    ("chair", "box", ((0.18, 0.24), (0.18, 0.24), (0.4, 0.5))),
    ("lamp", "cylinder", ((0.07, 0.1), (0, 0), (0.5, 0.7))),
    ("ball", "sphere", ((0.12, 0.2),)),
    ("cabinet", "box", ((0.25, 0.35), (0.18, 0.25), (0.45, 0.6))),
    ("bin", "cylinder", ((0.13, 0.18), (0, 0), (0.17, 0.24))),
    ("sofa", "box", ((0.5, 0.65), (0.25, 0.32), (0.2, 0.26))),
    ("vase", "sphere", ((0.1, 0.15),)),
    ("stool", "cylinder", ((0.16, 0.2), (0, 0), (0.22, 0.28))),
    ("box", "box", ((0.12, 0.2), (0.12, 0.2), (0.12, 0.2))),
    ("plant", "sphere", ((0.16, 0.22),)),
]

Shape = Literal["box", "sphere", "cylinder", "room"]


@dataclass(frozen=True)
class SceneObject:
    """One labelled primitive. ``half`` is (hx, hy, hz) for a box, (r, r, r) for a sphere, (r, r, hh) for a cylinder."""

    instance_id: int
    class_id: int
    shape: Shape
    center: np.ndarray  # [3] world
    half: np.ndarray  # [3]
    yaw: float  # rotation about world z (boxes)
    on: int = -1  # instance id of the object it stands on (-1: the floor)


@dataclass(frozen=True)
class _Texture:
    dirs: np.ndarray  # [K, 3] unit directions
    freq: np.ndarray  # [K] cycles per metre
    phase: np.ndarray  # [K]
    amp: np.ndarray  # [K]
    light: np.ndarray  # [3] RGB of the bright phase
    dark: np.ndarray  # [3] RGB of the dark phase
    tint: np.ndarray  # [3] secondary colour mixed in by a second, slower noise

    @property
    def wave_matrix(self) -> np.ndarray:
        """[3, K] float32: maps a point to the phases 2 pi f_k (d_k . p)."""
        return (self.dirs.T * (2 * np.pi * self.freq)).astype(np.float32)


@dataclass
class Scene:
    room_half: np.ndarray  # [2] half-extents in x, y
    room_height: float
    objects: list[SceneObject]
    textures: dict[int, _Texture]  # by instance id
    light_dir: np.ndarray  # [3] unit, towards the light
    ambient: float = 0.5


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6) % 6
    f = h * 6 - math.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def _make_texture(rng: np.random.Generator, colour: np.ndarray, n_waves: int = 14) -> _Texture:
    d = rng.normal(size=(n_waves, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    freq = np.exp(rng.uniform(np.log(2.0), np.log(30.0), n_waves))
    amp = rng.uniform(0.5, 1.0, n_waves)
    amp /= np.sqrt(np.sum(amp**2))
    tint = np.clip(colour[::-1] * 0.6 + rng.uniform(0.0, 0.4, 3), 0, 1)
    return _Texture(d, freq, rng.uniform(0, 2 * np.pi, n_waves), amp, colour, colour * 0.3, tint)


def _albedo(tex: _Texture, p: np.ndarray) -> np.ndarray:
    """[M, 3] world points -> [M, 3] RGB albedo in [0, 1]."""
    waves = p.astype(np.float32) @ tex.wave_matrix  # [M, K] = 2 pi f (d . p), float32 is ample here
    waves += tex.phase.astype(np.float32)
    np.sin(waves, out=waves)
    n = waves @ tex.amp.astype(np.float32)
    pattern = 0.5 + 0.5 * np.tanh(2.5 * n.astype(np.float64))  # sharpened: blob edges give corners
    n2 = waves[:, :3].sum(axis=1, dtype=np.float64) / np.sqrt(3)
    mix = 0.35 * (0.5 + 0.5 * np.tanh(n2))
    base = tex.dark + (tex.light - tex.dark) * pattern[:, None]
    return base * (1 - mix[:, None]) + tex.tint * mix[:, None]


_SHAPE_OF: dict[str, Shape] = {cls: shape for cls, shape, _ in _TEMPLATES}


def _draw_half(rng: np.random.Generator, shape: str, ranges: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Half-extents [3] of a primitive drawn from its template ranges (see ``_TEMPLATES``)."""
    if shape == "box":
        return np.array([rng.uniform(*r) for r in ranges])
    r = rng.uniform(*ranges[0])
    return np.array([r, r, r]) if shape == "sphere" else np.array([r, r, rng.uniform(*ranges[2])])


# small objects that can stand on others, and what they can stand on (flat tops wide enough for them)
_STACKABLE = ("vase", "box", "ball", "plant", "lamp", "bin")
_SUPPORTS = ("table", "cabinet", "sofa", "stool")
_STACK_HALF = {"vase": ((0.07, 0.1),), "box": ((0.07, 0.11), (0.07, 0.11), (0.06, 0.1)), "ball": ((0.07, 0.1),),
               "plant": ((0.08, 0.11),), "lamp": ((0.05, 0.07), (0, 0), (0.14, 0.2)),
               "bin": ((0.07, 0.1), (0, 0), (0.08, 0.11))}


def make_scene(seed: int, n_objects: int = 6, n_stacked: int = 0) -> Scene:
    """The scene for ``seed``: room size, object layout, classes, colours and textures.

    ``n_stacked`` small objects (a vase, a box, a lamp, ...) then stand on top of as many of the floor objects with a
    flat top (tables, cabinets, sofas, stools), at most one each, so that the scene has objects on objects: the
    nesting a coarse "the table with what stands on it" mask groups and a fine mask separates. They are drawn from
    their own random stream, so the floor objects, textures and camera path of a seed do not depend on ``n_stacked``;
    with fewer supports than ``n_stacked`` the scene has fewer stacked objects.
    """
    if n_objects < 0 or n_stacked < 0:
        raise ValueError(f"n_objects and n_stacked must be >= 0, got {n_objects}, {n_stacked}")
    rng = np.random.default_rng(seed)
    room_half = rng.uniform(2.9, 3.4, 2)
    room_height = float(rng.uniform(2.5, 2.8))
    order = rng.permutation(len(_TEMPLATES))
    objects: list[SceneObject] = []
    footprints: list[tuple[float, float, float]] = []  # (x, y, radius)
    for k in range(n_objects):
        cls, shape, ranges = _TEMPLATES[order[k % len(_TEMPLATES)]]
        half = _draw_half(rng, shape, ranges)
        reach = float(np.hypot(half[0], half[1]))
        for attempt in range(400):
            spread = 1.3 + 0.002 * attempt  # widen slowly when crowded
            xy = rng.uniform(-spread, spread, 2)
            if np.hypot(*xy) > spread:
                continue
            if all(np.hypot(xy[0] - x, xy[1] - y) > reach + rr + 0.08 for x, y, rr in footprints):
                break
        footprints.append((float(xy[0]), float(xy[1]), reach))
        center = np.array([xy[0], xy[1], half[2]])
        objects.append(SceneObject(FIRST_OBJECT_ID + k, _CLS[cls], shape, center, half, float(rng.uniform(0, np.pi))))
    textures: dict[int, _Texture] = {}
    room_colours = [np.array([0.62, 0.47, 0.32]), np.array([0.85, 0.85, 0.8])] + [
        _hsv_to_rgb(float(rng.uniform()), 0.25, 0.8) for _ in range(4)]
    for iid, colour in enumerate(room_colours):
        textures[iid] = _make_texture(rng, colour)
    hue0 = rng.uniform()
    for k, obj in enumerate(objects):
        hue = (hue0 + k / max(n_objects, 1)) % 1.0
        colour = _hsv_to_rgb(hue, float(rng.uniform(0.6, 0.9)), float(rng.uniform(0.75, 0.95)))
        textures[obj.instance_id] = _make_texture(rng, colour)
    if n_stacked:
        _stack_objects(np.random.default_rng([seed, 1]), objects, textures, n_stacked, hue0)
    light = np.array([0.35, 0.55, 1.0])
    return Scene(room_half, room_height, objects, textures, light / np.linalg.norm(light))


def _stack_objects(rng: np.random.Generator, objects: list[SceneObject], textures: dict[int, _Texture],
                   n_stacked: int, hue0: float) -> None:
    """Put up to ``n_stacked`` small objects on the tops of the supports among ``objects`` (appended in place)."""
    supports = [o for o in objects if CLASS_NAMES[o.class_id] in _SUPPORTS]
    picks = rng.permutation(len(supports))[:n_stacked]
    n_floor = len(objects)
    for j, si in enumerate(picks.tolist()):
        sup = supports[si]
        cls = _STACKABLE[int(rng.integers(len(_STACKABLE)))]
        shape = _SHAPE_OF[cls]
        half = _draw_half(rng, shape, _STACK_HALF[cls])
        # somewhere on the support's top, the whole footprint inside it (a stool's top is a disc)
        reach = float(np.hypot(half[0], half[1])) if shape == "box" else float(half[0])
        if sup.shape == "box":
            room = np.maximum(sup.half[:2] - reach, 0.0)
        else:  # a disc of radius r: the square inside it of half side r / sqrt(2)
            room = np.full(2, max(sup.half[0] / math.sqrt(2) - reach, 0.0))
        offset = _rot_z(sup.yaw) @ np.array([rng.uniform(-room[0], room[0]), rng.uniform(-room[1], room[1]), 0.0])
        top = sup.center[2] + sup.half[2]
        center = np.array([sup.center[0] + offset[0], sup.center[1] + offset[1], top + half[2]])
        iid = FIRST_OBJECT_ID + n_floor + j
        objects.append(SceneObject(iid, _CLS[cls], shape, center, half, float(rng.uniform(0, np.pi)), on=sup.instance_id))
        hue = (hue0 + (j + 0.5) / max(n_floor, 1)) % 1.0  # between the floor objects' hues
        colour = _hsv_to_rgb(hue, float(rng.uniform(0.6, 0.9)), float(rng.uniform(0.75, 0.95)))
        textures[iid] = _make_texture(rng, colour)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
