"""SlamSystem: the frontend, the mapper and the semantic worker running together.

Data flows one way: ``push(frame)`` tracks in the caller's thread and returns the pose; keyframes (and every
``mapping_frame_every``-th frame when no keyframe was made) go to the mapping worker; keyframes also go to the semantic
worker (segmentation + image-text encoding), whose results feed the mapper's extra loss. Readers (render, query,
export, status) work on a snapshot of the map taken under a short lock; they never wait for tracking.

Queue policy when the workers fall behind (both queues are bounded by ``system.mapping_queue`` /
``system.semantic_queue``, keyframes by ``system.keyframe_queue``):

- mapping: keyframes are never dropped (they are the map). When the queue is full a new *mapping frame* is dropped and
  counted (``dropped.mapping_frames``). When ``system.keyframe_queue`` keyframes already wait for insertion, the frame
  that made a new one waits in ``push`` (backpressure: tracking slows down to the map's pace, a live stream skips
  frames meanwhile) until the insertion thread takes the queue, at most ``system.keyframe_queue_wait_s``; past that
  the keyframe is queued anyway. So the keyframes held are at most twice the bound (the queue and the batch being
  inserted) unless insertion makes no progress for that long, and then the queue grows by at most one keyframe per
  wait. Keyframe moves (bundle adjustment) queued right after other moves merge into them, the later pose winning, so
  pose jobs never outnumber the other jobs by more than one. ``status()["backpressure"]`` counts the waits (and their
  seconds), the overflows and the merged moves. An insertion thread at the process priority (``system.insert_nice``) puts
  each keyframe's Gaussians into the map as soon as its pointmap is ready; a niced optimisation thread
  (``system.worker_nice``) runs ``mapping.iterations_per_keyframe`` iterations after the latest new view, one at a
  time, so a backlog of keyframes shares one optimisation budget and never delays insertion by more than one
  iteration. ``status()["map_lag"]`` says how far the map is behind.
- semantics: when full, the oldest keyframe waiting for segmentation is skipped and counted
  (``dropped.semantic_keyframes``); its Gaussians still get features through the neighbouring keyframes' losses.

With ``system.synchronous`` the same jobs run inline after each frame (deterministic: used by evaluation and tests).
"""

from .preload import preload
from .queries import QueryResult, RenderKind, TextQueryUnavailable
from .slam import SlamSystem
from .timing import StageTimer

__all__ = ["QueryResult", "RenderKind", "SlamSystem", "StageTimer", "TextQueryUnavailable", "preload"]
