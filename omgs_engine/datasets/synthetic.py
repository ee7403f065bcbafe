"""Procedural indoor scenes with exact ground truth, rendered by an independent numpy ray caster.

The scene (world z up, metres): a closed room (floor z = 0, four walls, ceiling) and ``n_objects`` labelled objects
standing on the floor near the middle (boxes, spheres, vertical cylinders; each with a class name such as "chair",
"table", "lamp"), and optionally (``n_stacked``) small objects standing on the tables, cabinets, sofas
and stools among them. Every surface has its own solid procedural texture (a sum of random 3D sinusoids, 2-30 cycles/m,
sharpened; never periodic, so KLT / ORB and photometric losses have signal) in its own colour. Shading is Lambertian
with a fixed directional light plus ambient: view independent, so a surface point has the same colour in every frame.

The camera walks an arc around the objects at hand-held speed (~0.3 m/s at 30 fps) with smooth positional and roll
wobble, always looking at the objects. Rays through pixel centres are intersected analytically with every primitive;
the nearest hit gives RGB, z-depth (metres), class label and instance id. Everything is deterministic by seed.

Instance ids: 0 floor, 1 ceiling, 2-5 walls, 6.. objects (the stacked ones last). Class ids index :data:`CLASS_NAMES`.
Part ids (``RenderedView.parts``, for part-level evaluation): ``PART_STRIDE`` (8) * instance + face, the face of a
box its side (0-5: 2 * axis of the box frame + 1 for the positive side), of a cylinder 0 side / 1 bottom cap / 2 top
cap, a sphere and each room surface one part (0).

``write_tum`` writes the TUM layout (plus labels/, instances/, classes.json) that :mod:`.tum` reads back;
``write_video`` writes an mp4 (OpenCV's ``mp4v`` codec, the one opencv-headless can encode here).
"""

from __future__ import annotations

import argparse
import json
import math
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Literal

import numpy as np

from ..camera import Intrinsics
from .base import Dataset, RawFrame, parse_size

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
_EPS = 1e-6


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


# ------------------------------------------------------------------------------------------------ ray intersection


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _hit_box(o: np.ndarray, d: np.ndarray, obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    """Slab test in the box frame. o [3], d [M, 3] -> t [M] (inf = miss), entry axis [M]."""
    Rt = _rot_z(obj.yaw).T
    ol = Rt @ (o - obj.center)
    dl = d @ Rt.T
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1 = (-obj.half - ol) * inv
        t2 = (obj.half - ol) * inv
    tn = np.minimum(t1, t2)
    tf = np.maximum(t1, t2)
    tn = np.where(np.isnan(tn), -np.inf, tn)
    tf = np.where(np.isnan(tf), np.inf, tf)
    t_near, axis = tn.max(axis=1), tn.argmax(axis=1)
    t_far = tf.min(axis=1)
    hit = (t_near <= t_far) & (t_near > _EPS)
    return np.where(hit, t_near, np.inf), axis


def _box_normal(d: np.ndarray, axis: np.ndarray, obj: SceneObject) -> np.ndarray:
    R = _rot_z(obj.yaw)
    dl = d @ R  # = (R^T d^T)^T
    n = np.zeros_like(d)
    rows = np.arange(len(d))
    n[rows, axis] = -np.sign(dl[rows, axis])
    return n @ R.T


def _hit_sphere(o: np.ndarray, d: np.ndarray, obj: SceneObject) -> np.ndarray:
    oc = o - obj.center
    a = np.einsum("ij,ij->i", d, d)
    b = d @ oc
    c = oc @ oc - obj.half[0] ** 2
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > _EPS), t, np.inf)


def _hit_cylinder(o: np.ndarray, d: np.ndarray, obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    """Vertical capped cylinder -> t [M], is_cap [M]."""
    r, hh = obj.half[0], obj.half[2]
    oc = o - obj.center
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = d[:, 0] * oc[0] + d[:, 1] * oc[1]
    c = oc[0] ** 2 + oc[1] ** 2 - r * r
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / a
        z_side = oc[2] + t_side * d[:, 2]
        side_ok = (disc >= 0) & (a > 1e-12) & (t_side > _EPS) & (np.abs(z_side) <= hh)
        t_side = np.where(side_ok, t_side, np.inf)
        t_cap = np.inf
        for zc in (hh, -hh):
            tc = (zc - oc[2]) / d[:, 2]
            px, py = oc[0] + tc * d[:, 0], oc[1] + tc * d[:, 1]
            ok = (tc > _EPS) & (px * px + py * py <= r * r)
            t_cap = np.minimum(t_cap, np.where(ok, tc, np.inf))
    is_cap = t_cap < t_side
    return np.minimum(t_side, t_cap), is_cap


def _hit_room(o: np.ndarray, d: np.ndarray, scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exit point of the room box from inside -> t [M], instance [M], inward normal [M, 3]."""
    lo = np.array([-scene.room_half[0], -scene.room_half[1], 0.0])
    hi = np.array([scene.room_half[0], scene.room_half[1], scene.room_height])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axes = np.where(d > 0, (hi - o) / d, np.where(d < 0, (lo - o) / d, np.inf))
    axis = t_axes.argmin(axis=1)
    rows = np.arange(len(d))
    t = t_axes[rows, axis]
    positive = d[rows, axis] > 0
    # instances: floor 0, ceiling 1, walls 2 (x-), 3 (x+), 4 (y-), 5 (y+)
    inst = np.where(axis == 2, np.where(positive, 1, 0), 2 + 2 * axis + positive.astype(np.int64))
    n = np.zeros_like(d)
    n[rows, axis] = np.where(positive, -1.0, 1.0)
    return t, inst, n


def _bounding_radius(obj: SceneObject) -> float:
    if obj.shape == "sphere":
        return float(obj.half[0])
    if obj.shape == "cylinder":
        return float(np.hypot(obj.half[0], obj.half[2]))
    return float(np.linalg.norm(obj.half))


def _candidate_rays(obj: SceneObject, T_wc: np.ndarray, k: Intrinsics) -> np.ndarray | None:
    """Flat indices of the pixels whose rays can hit ``obj`` (a conservative box around its bounding sphere's image),
    or None when it is entirely behind the camera or outside the view."""
    rho = _bounding_radius(obj) * 1.01 + 1e-3
    c = T_wc[:3, :3].T @ (obj.center - T_wc[:3, 3])
    if c[2] < -rho:
        return None
    if c[2] - rho <= 1e-3:  # the camera is inside the bounding sphere's depth range: test every ray
        return np.arange(k.width * k.height)
    xs = [(c[0] + a) / (c[2] + b) for a in (-rho, rho) for b in (-rho, rho)]
    ys = [(c[1] + a) / (c[2] + b) for a in (-rho, rho) for b in (-rho, rho)]
    u0 = max(int(np.floor(k.fx * min(xs) + k.cx)) - 1, 0)
    u1 = min(int(np.ceil(k.fx * max(xs) + k.cx)) + 1, k.width - 1)
    v0 = max(int(np.floor(k.fy * min(ys) + k.cy)) - 1, 0)
    v1 = min(int(np.ceil(k.fy * max(ys) + k.cy)) + 1, k.height - 1)
    if u0 > u1 or v0 > v1:
        return None
    vv, uu = np.meshgrid(np.arange(v0, v1 + 1), np.arange(u0, u1 + 1), indexing="ij")
    return (vv * k.width + uu).ravel()


@dataclass
class RenderedView:
    image: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32 z-depth, metres
    labels: np.ndarray  # [H, W] int32 class ids
    instances: np.ndarray  # [H, W] int32 instance ids
    parts: np.ndarray | None = None  # [H, W] int32 part ids: PART_STRIDE * instance + face (see render_view)


@lru_cache(maxsize=4)
def _camera_rays(k: Intrinsics) -> np.ndarray:
    """[H*W, 3] rays through the pixel centres with unit z (row-major pixels)."""
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    d = np.stack([(u.ravel() - k.cx) / k.fx, (v.ravel() - k.cy) / k.fy, np.ones(u.size)], axis=1)
    d.setflags(write=False)
    return d


def render_view(scene: Scene, T_wc: np.ndarray, intrinsics: Intrinsics) -> RenderedView:
    """Ray-cast one view. T_wc [4, 4] camera-to-world (x right, y down, z forward)."""
    k = intrinsics
    d_cam = _camera_rays(k)
    R, o = T_wc[:3, :3], T_wc[:3, 3].astype(np.float64)
    d = d_cam @ R.T  # z component in camera = 1, so the ray parameter t is the z-depth
    best_t, inst, normal = _hit_room(o, d, scene)
    extra: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # instance -> (ray indices tested, per-ray extra)
    for obj in scene.objects:
        rows = _candidate_rays(obj, T_wc, k)
        if rows is None:
            continue
        dr = d[rows]
        if obj.shape == "box":
            t, aux = _hit_box(o, dr, obj)
        elif obj.shape == "sphere":
            t, aux = _hit_sphere(o, dr, obj), None
        else:
            t, aux = _hit_cylinder(o, dr, obj)
        closer = t < best_t[rows]
        best_t[rows[closer]] = t[closer]
        inst[rows[closer]] = obj.instance_id
        if aux is not None:
            full = np.zeros(len(d), dtype=aux.dtype)
            full[rows] = aux
            extra[obj.instance_id] = full
    by_id = {obj.instance_id: obj for obj in scene.objects}
    class_of = np.array([_CLS["floor"], _CLS["ceiling"]] + [_CLS["wall"]] * 4
                        + [obj.class_id for obj in scene.objects], dtype=np.int32)
    # shade surface by surface on contiguous slices of the rays sorted by instance
    order = np.argsort(inst, kind="stable")
    ids, starts = np.unique(inst[order], return_index=True)
    ends = np.r_[starts[1:], len(order)]
    d_s, t_s, n_s = d[order], best_t[order], normal[order]
    p_s = o + t_s[:, None] * d_s
    rgb_s = np.empty_like(p_s)
    face_s = np.zeros(len(order), dtype=np.int32)
    for iid, a, b in zip(ids.tolist(), starts.tolist(), ends.tolist()):
        if iid >= FIRST_OBJECT_ID:
            obj = by_id[iid]
            aux = extra[iid][order[a:b]] if iid in extra else None
            if obj.shape == "box":
                n_s[a:b] = _box_normal(d_s[a:b], aux, obj)
                local = n_s[a:b] @ _rot_z(obj.yaw)  # the normal in the box frame, along the slab test's entry axis
                face_s[a:b] = 2 * aux + (local[np.arange(b - a), aux] > 0)
            elif obj.shape == "sphere":
                n_s[a:b] = (p_s[a:b] - obj.center) / obj.half[0]
            else:
                rel = p_s[a:b] - obj.center
                nm = np.zeros_like(rel)
                nm[:, :2] = rel[:, :2] / obj.half[0]
                nm[aux] = np.array([0.0, 0.0, 1.0]) * np.sign(rel[aux, 2:3])
                n_s[a:b] = nm
                face_s[a:b] = np.where(aux, 1 + (rel[:, 2] > 0), 0)  # side 0, bottom cap 1, top cap 2
        shade = scene.ambient + (1 - scene.ambient) * np.clip(n_s[a:b] @ scene.light_dir, 0, None)
        rgb_s[a:b] = _albedo(scene.textures[iid], p_s[a:b]) * shade[:, None]
    rgb = np.empty_like(rgb_s)
    rgb[order] = rgb_s
    face = np.empty_like(face_s)
    face[order] = face_s
    shape = (k.height, k.width)
    return RenderedView(
        image=np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8).reshape(*shape, 3),
        depth=best_t.astype(np.float32).reshape(shape),
        labels=class_of[inst].reshape(shape),
        instances=inst.astype(np.int32).reshape(shape),
        parts=(PART_STRIDE * inst + face).astype(np.int32).reshape(shape),
    )


# ------------------------------------------------------------------------------------------------ camera path


def _look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    f = target - eye
    f /= np.linalg.norm(f)
    x = np.cross(f, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, f], axis=1)
    T[:3, 3] = eye
    return T


def camera_path(seed: int, frames: int, scene: Scene, fps: float = 30.0) -> np.ndarray:
    """[F, 4, 4] T_wc: an arc around the objects at ~0.3 m/s with smooth hand-held wobble, looking at them."""
    rng = np.random.default_rng(seed + 7919)
    t = np.arange(frames) / fps
    radius = float(rng.uniform(2.1, 2.4))
    theta0 = float(rng.uniform(0, 2 * np.pi))
    omega = float(rng.choice([-1, 1]) * rng.uniform(0.12, 0.15))  # rad/s: ~0.3 m/s along the arc
    floor = [o.center for o in scene.objects if o.on < 0]  # stacked objects do not move the arc
    centre = np.mean(floor, axis=0) if floor else np.array([0.0, 0.0, 0.5])
    centre = np.array([centre[0], centre[1], 0.35])

    def wobble(amp: float, n: int = 3) -> np.ndarray:
        f = rng.uniform(0.15, 1.2, n)
        ph = rng.uniform(0, 2 * np.pi, n)
        a = rng.uniform(0.5, 1.0, n) * amp / np.sqrt(n)
        return (a[:, None] * np.sin(2 * np.pi * f[:, None] * t[None] + ph[:, None])).sum(axis=0)

    theta = theta0 + omega * t + wobble(0.05)
    r = radius + wobble(0.12)
    eye = np.stack([r * np.cos(theta), r * np.sin(theta), 1.35 + wobble(0.1)], axis=1)
    target = centre[None] + np.stack([wobble(0.25), wobble(0.25), wobble(0.12)], axis=1)
    roll = wobble(math.radians(5))
    return np.stack([_look_at(eye[i], target[i], roll[i]) for i in range(frames)])


# ------------------------------------------------------------------------------------------------ the sequence


class SyntheticSequence(Dataset):
    """A rendered synthetic sequence; every frame has depth, labels, instances and GT pose.

    Frames are rendered once and held in memory: all up front when the sequence has at most ``EAGER_PIXELS`` pixels
    in total, otherwise on first access with the ``CACHE_FRAMES`` most recently used kept (same pixels either way).
    """

    has_depth = True
    EAGER_PIXELS = 24_000_000  # e.g. 300 frames at 320x240
    CACHE_FRAMES = 64

    def __init__(self, seed: int, scene: Scene, intrinsics: Intrinsics, poses: np.ndarray, *, supersample: int = 1,
                 fps: float = 30.0, eager: bool | None = None):
        super().__init__(intrinsics, len(poses))
        self.name = f"synthetic:{seed}"
        self.seed = seed
        self.scene = scene
        self.fps = fps
        self.supersample = supersample
        self.class_names = list(CLASS_NAMES)
        self.poses = poses
        self.eager = eager if eager is not None else len(poses) * intrinsics.width * intrinsics.height <= self.EAGER_PIXELS
        self._views: OrderedDict[int, RenderedView] = OrderedDict()
        if self.eager:
            for r in range(len(poses)):
                self._views[r] = self._render(r)

    def _render(self, r: int) -> RenderedView:
        return render_view_antialiased(self.scene, self.poses[r], self.native_intrinsics, self.supersample)

    def view(self, r: int) -> RenderedView:
        """The rendered view of raw frame ``r`` (rendered now if not held)."""
        v = self._views.get(r)
        if v is None:
            v = self._views[r] = self._render(r)
            if not self.eager and len(self._views) > self.CACHE_FRAMES:
                self._views.popitem(last=False)
        elif not self.eager:
            self._views.move_to_end(r)
        return v

    def _raw_timestamp(self, r: int) -> float:
        return r / self.fps

    def _raw_pose(self, r: int) -> np.ndarray:
        return self.poses[r]

    def _raw_read(self, r: int) -> RawFrame:
        v = self.view(r)
        return RawFrame(v.image, v.depth, v.labels, v.instances)


def synthetic_intrinsics(width: int, height: int, hfov_deg: float = 62.0) -> Intrinsics:
    return Intrinsics.from_fov(width, height, hfov_deg)


def render_view_antialiased(scene: Scene, T_wc: np.ndarray, intrinsics: Intrinsics, supersample: int) -> RenderedView:
    """RGB averaged over ``supersample`` x ``supersample`` rays per pixel (odd, so the middle ray is the pixel centre);
    depth, labels and instances are those of the middle ray (exact at the pixel centre)."""
    if supersample == 1:
        return render_view(scene, T_wc, intrinsics)
    if supersample < 1 or supersample % 2 == 0:
        raise ValueError(f"supersample must be an odd number >= 1, got {supersample}")
    s, k = supersample, intrinsics
    hi = render_view(scene, T_wc, k.scaled(k.width * s, k.height * s))
    rgb = hi.image.astype(np.float64).reshape(k.height, s, k.width, s, 3).mean(axis=(1, 3))
    c = s // 2
    return RenderedView(np.round(rgb).astype(np.uint8), hi.depth[c::s, c::s].copy(), hi.labels[c::s, c::s].copy(),
                        hi.instances[c::s, c::s].copy(), hi.parts[c::s, c::s].copy())


def render_sequence(seed: int, frames: int = 60, width: int = 320, height: int = 240,
                    n_objects: int = 6, *, supersample: int = 1, n_stacked: int = 0) -> SyntheticSequence:
    """Render ``frames`` views of the scene of ``seed`` at ``width x height``.

    ``supersample`` (odd) antialiases the RGB with that many rays per pixel side (cost grows with its square).
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if width < 8 or height < 8:
        raise ValueError(f"image size must be at least 8x8, got {width}x{height}")
    scene = make_scene(seed, n_objects, n_stacked)
    K = synthetic_intrinsics(width, height)
    poses = camera_path(seed, frames, scene)
    if supersample < 1 or supersample % 2 == 0:
        raise ValueError(f"supersample must be an odd number >= 1, got {supersample}")
    return SyntheticSequence(seed, scene, K, poses, supersample=supersample)


def write_tum(seq: Dataset, out_dir: str | Path) -> Path:
    """Write ``seq`` in the TUM RGB-D layout plus labels/ and instances/ (uint16 PNG, 65535 = none) and classes.json."""
    import cv2

    from ..io.tum import write_tum as write_traj
    from .io import write_label_png

    out = Path(out_dir)
    for sub in ("rgb", "depth", "labels", "instances"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    rgb_lines = ["# color images", "# timestamp filename"]
    depth_lines = ["# depth maps", "# timestamp filename"]
    ts, poses = [], []
    for f in seq:
        name = f"{f.timestamp:.6f}.png"
        cv2.imwrite(str(out / "rgb" / name), f.image[:, :, ::-1])
        rgb_lines.append(f"{f.timestamp:.6f} rgb/{name}")
        if f.depth is not None:
            d = np.clip(np.round(f.depth * 5000.0), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(out / "depth" / name), d)
            depth_lines.append(f"{f.timestamp:.6f} depth/{name}")
        for sub, a in (("labels", f.labels), ("instances", f.instances)):
            if a is not None:
                write_label_png(out / sub / name, a)
        if f.gt_T_wc is not None:
            ts.append(f.timestamp)
            poses.append(f.gt_T_wc)
    (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if poses:
        write_traj(out / "groundtruth.txt", np.array(ts), np.stack(poses))
    k = seq.intrinsics
    (out / "intrinsics.yaml").write_text(
        f"# synthetic pinhole camera ({seq.name})\nwidth: {k.width}\nheight: {k.height}\nfx: {k.fx!r}\nfy: {k.fy!r}\n"
        f"cx: {k.cx!r}\ncy: {k.cy!r}\ndistortion: []\ndepth_scale: 5000.0\n")
    meta: dict = {"class_names": seq.class_names or []}
    scene = getattr(seq, "scene", None)
    if scene is not None:
        meta["instances"] = [{"id": 0, "class": "floor"}, {"id": 1, "class": "ceiling"}] + [
            {"id": i, "class": "wall"} for i in range(2, 6)] + [
            {"id": o.instance_id, "class": CLASS_NAMES[o.class_id], "shape": o.shape,
             "center": [round(float(c), 6) for c in o.center], "half_extents": [round(float(c), 6) for c in o.half],
             **({"on": o.on} if o.on >= 0 else {})}
            for o in scene.objects]
    (out / "classes.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out


def write_video(seq: Dataset, path: str | Path, fps: float = 30.0) -> Path:
    """Write the RGB frames as an mp4 (codec ``mp4v``); raises RuntimeError when OpenCV cannot open the writer."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    k = seq.intrinsics
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (k.width, k.height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write an mp4v video to {path}")
    try:
        for f in seq:
            writer.write(np.ascontiguousarray(f.image[:, :, ::-1]))
    finally:
        writer.release()
    return path


def cmd_synth(args: argparse.Namespace) -> int:
    """``omgs synth``: render a sequence and write it in the TUM layout."""
    w, h = parse_size(args.size)
    stacked = getattr(args, "stacked", 0)
    seq = render_sequence(args.seed, args.frames, w, h, args.objects, supersample=getattr(args, "supersample", 1),
                          n_stacked=stacked)
    out = write_tum(seq, args.out)
    n_stacked = sum(o.on >= 0 for o in seq.scene.objects)
    print(f"wrote {len(seq)} frames {w}x{h} of synthetic scene {args.seed} ({args.objects} objects"
          f"{f', {n_stacked} standing on others' if stacked else ''}) to {out}")
    return 0
