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

``write_tum`` writes the TUM layout (plus labels/, instances/, classes.json) that :mod:`omgs_engine.datasets.tum` reads back;
``write_video`` writes an mp4 (OpenCV's ``mp4v`` codec, the one opencv-headless can encode here).

Modules: :mod:`.scene` (layout, classes, textures), :mod:`.raycast` (the ray caster), :mod:`.camera_path` (intrinsics
and the camera's arc), :mod:`.sequence` (the :class:`Dataset`), :mod:`.writers` (TUM layout, mp4).
"""

from .camera_path import camera_path, synthetic_intrinsics
from .raycast import RenderedView, render_view, render_view_antialiased
from .scene import CLASS_NAMES, FIRST_OBJECT_ID, PART_STRIDE, Scene, SceneObject, make_scene
from .sequence import SyntheticSequence, render_sequence
from .writers import write_tum, write_video

__all__ = ["CLASS_NAMES", "FIRST_OBJECT_ID", "PART_STRIDE", "RenderedView", "Scene", "SceneObject", "SyntheticSequence",
           "camera_path", "make_scene", "render_sequence", "render_view", "render_view_antialiased",
           "synthetic_intrinsics", "write_tum", "write_video"]
