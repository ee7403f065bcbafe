"""The ray caster: rays through pixel centres intersected analytically with every primitive of a :class:`Scene`.

The nearest hit gives RGB (Lambertian shading of the surface's texture), z-depth, class label, instance and part id.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ...camera import Intrinsics
from .scene import _CLS, FIRST_OBJECT_ID, PART_STRIDE, Scene, SceneObject, _albedo, _rot_z

_EPS = 1e-6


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
