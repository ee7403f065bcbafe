"""The photometric mapper: keyframes (and mapping frames) in, an optimised Gaussian map out.

Views. Keyframes keep their ids (ints >= 0, from the frontend). Mapping frames (every ``mapping_frame_every``-th frame
when no keyframe was made) get the id ``-(frame_index + 1)``, negative so they never collide with keyframe ids.
Images are stored at the map resolution (``map_resolution`` = long side), float [0, 1].

Each ``optimize`` call runs ``iterations_per_keyframe`` iterations (unless told otherwise). One iteration renders one
view drawn from the window: the ``window_keyframes`` most recent keyframes, ``random_past_keyframes`` older keyframes
drawn at random for this call, and the mapping frames at least as recent as the oldest window keyframe. The loss is
    L = L_rgb(exposure(render), image) + isotropic_weight * L_iso + sum of the registered extra losses
with L_rgb = (1 - ssim_lambda) L1 + ssim_lambda (1 - SSIM) and exposure(c) = exp(a) c + b, one (a, b) per view
(identity for the first keyframe, which fixes the colour gauge, and for views not in the map, e.g. held-out
evaluation). Every ``prune_interval`` iterations (counted over all calls, since the system calls ``optimize(1)``
repeatedly; and at the end of the final refinement) Gaussians that became transparent or too large on screen are
pruned; with density control on, the 3DGS clone / split / prune runs every ``densify.interval`` iterations.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from ..camera import Intrinsics, resize_image
from ..config import MappingConfig
from ..keyframe import Keyframe
from .densify import DensityControl
from .depth_fill import fill_pointmap
from .gaussians import GaussianMap
from ..lie import se3_exp, se3_exp_t
from .losses import isotropic_loss, psnr, rgb_loss
from .render import RenderOutput


@dataclass
class MapView:
    """One training view at the map resolution."""

    id: int
    kind: Literal["keyframe", "mapping"]
    image: Tensor  # [H, W, 3] float in [0, 1]
    T_wc: np.ndarray  # [4, 4]
    intrinsics: Intrinsics
    frame_index: int = -1
    valid: Tensor | None = None  # [H, W] bool: pixels the camera saw (None: all); the loss ignores the others
    anchor: int | None = None  # mapping frames: the keyframe they move with (the latest one when they came)
    #: pose refinement: the photometric correction in the camera frame, T_wc @ correction is the pose the view is
    #: rendered with (the frontend's T_wc is kept apart, so a bundle adjustment that moves it keeps the correction)
    correction: np.ndarray | None = None
    pose_delta: torch.nn.Parameter | None = None  # [6] (rho, phi) of the step being fitted, folded in after each step

    def pose(self) -> np.ndarray:
        """The pose the view is rendered and fitted with."""
        return self.T_wc if self.correction is None else self.T_wc @ self.correction


def _rigid(T: np.ndarray) -> np.ndarray:
    """A Sim(3) [4, 4] with its scale taken out of the rotation block (the camera centre is kept)."""
    out = np.array(T, dtype=np.float64)
    s = float(np.cbrt(np.linalg.det(out[:3, :3])))
    out[:3, :3] /= s
    return out


def no_data_mask(image: np.ndarray, level: int = 2) -> np.ndarray:
    """[H, W] bool of the pixels that hold no camera data: the black fill undistortion leaves around a frame.

    A pixel is no-data when all its channels are <= ``level`` and its dark region touches the image border (so a
    black object inside the view is kept), grown by one pixel (the border pixels half blended with the fill). This is
    a heuristic for frames that arrive already undistorted without a mask; a frame whose very border is truly black
    loses that strip from the loss and from the map's seeding, nothing else.
    """
    from scipy import ndimage

    dark = image.max(axis=2) <= level
    if not dark.any():
        return dark
    lab, _ = ndimage.label(dark)
    edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    edge = edge[edge > 0]
    if len(edge) == 0:
        return np.zeros_like(dark)
    return ndimage.binary_dilation(np.isin(lab, edge), iterations=1)


def _valid_at(valid: np.ndarray, width: int, height: int) -> np.ndarray:
    """A valid-pixel mask resized to ``width`` x ``height``: valid where every source pixel under it is valid."""
    if valid.shape == (height, width):
        return valid
    return resize_image(valid.astype(np.float32), width, height, "area") >= 0.999


@runtime_checkable
class ExtraLoss(Protocol):
    """A loss term the mapper adds without knowing what it is (e.g. the semantic losses)."""

    name: str

    def parameters(self) -> Iterable[torch.nn.Parameter]: ...

    def __call__(self, out: RenderOutput, view: MapView, gmap: GaussianMap) -> Tensor: ...


def mapping_view_id(frame_index: int) -> int:
    """The view id of the mapping frame of ``frame_index`` (negative)."""
    return -(int(frame_index) + 1)


def _to_map_resolution(image: np.ndarray, intrinsics: Intrinsics, long_side: int) -> tuple[np.ndarray, Intrinsics]:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be [H, W, 3] uint8, got {image.shape} {image.dtype}")
    if (image.shape[1], image.shape[0]) != (intrinsics.width, intrinsics.height):
        raise ValueError(f"image is {image.shape[1]}x{image.shape[0]}, "
                         f"intrinsics {intrinsics.width}x{intrinsics.height}")
    target = intrinsics.fit_long_side(long_side) if max(intrinsics.width, intrinsics.height) > long_side else intrinsics
    return resize_image(image, target.width, target.height, "area"), target


class Mapper:
    def __init__(self, cfg: MappingConfig, gmap: GaussianMap | None = None, device: str | torch.device = "cpu",
                 feature_dim: int = 16, densify: bool | None = None, seed: int = 0):
        """``densify`` decides density control when ``cfg.densify.enabled`` is None (default off)."""
        self.cfg = cfg
        self.device = torch.device(device)
        self.gmap = gmap if gmap is not None else GaussianMap(feature_dim, self.device)
        self.gmap.renderer = cfg.renderer
        self.views: dict[int, MapView] = {}
        self.keyframe_order: list[int] = []
        self.exposure: dict[int, torch.nn.Parameter] = {}
        self.extra_losses: list[ExtraLoss] = []
        self.densify_enabled = bool(cfg.densify.enabled if cfg.densify.enabled is not None else densify)
        self.density = DensityControl(cfg.densify)
        self.iteration = 0
        self.rng = random.Random(seed)
        self._optimizer: torch.optim.Optimizer | None = None
        self._max_screen: Tensor | None = None
        self._pose_scale: float | None = None  # the first keyframe's median depth: the unit of pose translations
        #: bumped by every change of the map's parameters from outside a step but appends (re-anchoring, restore):
        #: a step computed outside the map lock is dropped when it changed meanwhile (see step_unlocked); appends
        #: (a keyframe's new Gaussians) are counted apart: the step's gradients still hold for the rows it saw
        self.version = 0
        self.appended = 0
        self.seeding: dict = {}  # the last keyframe's seeding: pointmap pixels offered, already explained, seeded
        self.budget_pruned = 0  # Gaussians dropped to keep max_gaussians
        self.seeded_total = 0  # Gaussians the keyframes seeded, over the map's life
        self.explained_total = 0  # pointmap samples not seeded because the map already explained them

    # ---------------------------------------------------------------------------------------------------------------
    # views
    def _register(self, view: MapView) -> MapView:
        old = self.views.get(view.id)
        if old is not None and view.correction is None:  # a view added again keeps its pose correction
            view.correction, view.pose_delta = old.correction, old.pose_delta
        self.views[view.id] = view
        # the first keyframe has no exposure parameters: its image fixes the colour gauge of the map. Otherwise the
        # map colours and every view's (a, b) share a free global scale / offset that drifts (measured: a = -0.017 on
        # all four keyframes of the antialiased synthetic scene, so renders without exposure, i.e. held-out views,
        # were 1.7 % too bright)
        anchor = view.kind == "keyframe" and self.keyframe_order[:1] == [view.id]
        if self.cfg.exposure_compensation and view.id not in self.exposure and not anchor:
            p = torch.nn.Parameter(torch.zeros(2, device=self.device))
            self.exposure[view.id] = p
            if self._optimizer is not None:
                self._optimizer.add_param_group({"params": [p], "lr": self.cfg.lr_exposure,
                                                 "name": f"exposure{view.id}"})
        # pose refinement (MonoGS): every training view but the first keyframe (the gauge) gets a pose correction
        if self.cfg.lr_pose > 0 and view.pose_delta is None and not anchor:
            if view.correction is None:
                view.correction = np.eye(4)
            view.pose_delta = torch.nn.Parameter(torch.zeros(6, device=self.device))
            if self._optimizer is not None:
                self._optimizer.add_param_group({"params": [view.pose_delta], "lr": self.cfg.lr_pose,
                                                 "name": f"pose{view.id}"})
        return view

    def _valid_mask(self, image: np.ndarray, valid: np.ndarray | None) -> np.ndarray | None:
        """The view's valid pixels at its own resolution: given, or :func:`no_data_mask` (``mask_no_data``)."""
        if valid is not None:
            valid = np.asarray(valid, bool)
            if valid.shape != image.shape[:2]:
                raise ValueError(f"valid mask is {valid.shape}, image {image.shape[:2]}")
            return valid
        if not self.cfg.mask_no_data:
            return None
        return ~no_data_mask(image)

    def _view_mask(self, valid: np.ndarray | None, intr: Intrinsics) -> Tensor | None:
        if valid is None or bool(valid.all()):
            return None
        return torch.as_tensor(_valid_at(valid, intr.width, intr.height), device=self.device)

    def add_keyframe(self, kf: Keyframe, valid: np.ndarray | None = None) -> MapView:
        """Lift the keyframe's pointmap into Gaussians (one per pixel at the map resolution) and register its view.

        ``valid`` [H, W] bool (the keyframe's image size): the pixels the camera saw; default :func:`no_data_mask`.
        No Gaussian is seeded outside them and the photometric loss ignores them."""
        img, intr = _to_map_resolution(kf.image, kf.intrinsics, self.cfg.map_resolution)
        seen = self._valid_mask(kf.image, valid)
        T = np.asarray(kf.T_wc, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"keyframe {kf.id}: T_wc must be a finite 4x4 matrix")
        h, w = kf.points.shape[:2]
        if (w, h) != (kf.intrinsics.width, kf.intrinsics.height) or kf.confidence.shape != (h, w):
            raise ValueError(f"keyframe {kf.id}: points {kf.points.shape} / confidence {kf.confidence.shape} do not "
                             f"match the {kf.intrinsics.width}x{kf.intrinsics.height} image")
        stride = max(self.cfg.pixel_stride, round(kf.intrinsics.width / intr.width))
        points, confidence = kf.points, kf.confidence
        if self.cfg.fill_holes:  # sparse pointmaps: interpolate depth into holes (low confidence), see depth_fill
            points, confidence = fill_pointmap(points, confidence, kf.intrinsics,
                                               max_hole_px=self.cfg.fill_max_hole_px * kf.intrinsics.width / 320)
        if seen is not None:
            pv = _valid_at(seen, w, h)
            confidence = np.where(pv, confidence, 0.0).astype(np.float32)
        if self._pose_scale is None:
            z = points[..., 2][(confidence > 0) & np.isfinite(points[..., 2]) & (points[..., 2] > 0)]
            self._pose_scale = float(np.median(z)) if z.size else 1.0
        pts = points[::stride, ::stride].reshape(-1, 3).astype(np.float64)
        col = kf.image[::stride, ::stride].reshape(-1, 3).astype(np.float32) / 255.0
        conf = confidence[::stride, ::stride].reshape(-1)
        valid = conf > 0
        explained = 0
        if self.cfg.seed_unexplained and len(self.gmap) > 0:
            covered = self.explained(T, kf.intrinsics, stride, points[::stride, ::stride],
                                     kf.image[::stride, ::stride]).reshape(-1)
            explained = int((valid & covered).sum())
            valid &= ~covered
        pw = pts[valid] @ T[:3, :3].T + T[:3, 3]  # a Sim(3) T_wc folds its scale into the points
        focal = kf.intrinsics.fx / stride  # footprint = world distance / focal (a Sim(3) scale is in the distance)
        before = len(self.gmap)
        self.gmap.add_from_pointmap(pw, col[valid], conf[valid], kf.id, cam_center=T[:3, 3], focal=focal,
                                    conf_threshold=self.cfg.confidence_threshold,
                                    voxel_size=self.cfg.voxel_size or None,
                                    init_opacity=self.cfg.init_opacity, init_scale=self.cfg.init_scale,
                                    optimizer=self._optimizer)
        self.appended += 1
        seeded = len(self.gmap) - before
        self.seeding = {"keyframe": int(kf.id), "candidates": int((conf > 0).sum()), "explained": explained,
                        "seeded": seeded}
        self.seeded_total += seeded
        self.explained_total += explained
        self.enforce_budget(protect=int(kf.id))
        view = MapView(kf.id, "keyframe", torch.as_tensor(img, device=self.device).float() / 255.0, T, intr,
                       kf.frame_index, self._view_mask(seen, intr))
        if kf.id not in self.views:
            self.keyframe_order.append(kf.id)
        return self._register(view)

    @torch.no_grad()
    def explained(self, T_wc: np.ndarray, intrinsics: Intrinsics, stride: int, points: np.ndarray,
                  colors: np.ndarray | None = None) -> np.ndarray:
        """[h, w] bool over the strided pointmap grid ``points`` [h, w, 3] (camera frame, pixel (stride i, stride j)
        of ``intrinsics``): True where the map already explains the point, so a new keyframe seeds nothing there.

        Explained: the map renders opaque there (alpha >= ``seed_alpha``) and its surface is not behind the new point
        by more than ``seed_depth_margin`` of the point's depth (a surface in front of the map, e.g. an object that
        came into view before a wall the map holds, is not explained), and, with ``seed_color_error`` > 0 and
        ``colors`` [h, w, 3] uint8 given, its colour there is within that of the new image's (mean absolute error over
        the channels, in [0, 1], after a per-channel gain and offset fitted over the opaque pixels, and refitted on
        those it explains, takes the camera's exposure change out). The render is at the keyframe's pose with one
        pixel per grid point, so the test is per Gaussian that would be seeded. SplaTAM's densification mask
        (silhouette, then depth error) is the same idea."""
        h, w = points.shape[:2]
        grid = replace(intrinsics, fx=intrinsics.fx / stride, fy=intrinsics.fy / stride, cx=intrinsics.cx / stride,
                       cy=intrinsics.cy / stride, width=w, height=h)
        out = self.gmap.render(T_wc, grid, features=False)
        alpha = out.alpha.reshape(h, w).cpu().numpy()
        depth = out.mean_depth().reshape(h, w).cpu().numpy()  # camera units of T_wc (a Sim(3) scale divides out)
        z = points[..., 2]
        behind = depth > z * (1.0 + self.cfg.seed_depth_margin)
        ok = (alpha >= self.cfg.seed_alpha) & ~behind
        if self.cfg.seed_color_error > 0 and colors is not None and ok.sum() >= 16:
            ren = out.color.reshape(h, w, 3).cpu().numpy().astype(np.float64)
            img = np.asarray(colors, dtype=np.float64)[:h, :w] / 255.0
            fit, use = ren.copy(), ok.copy()
            for _ in range(3):  # least-squares img ~ gain * render + offset, refitted on the pixels it explains
                if use.sum() < 16:
                    break
                for c in range(3):
                    A = np.stack([ren[..., c][use], np.ones(int(use.sum()))], 1)
                    gain, offset = np.linalg.lstsq(A, img[..., c][use], rcond=None)[0]
                    fit[..., c] = gain * ren[..., c] + offset
                use = ok & (np.abs(fit - img).mean(axis=2) <= self.cfg.seed_color_error)
            ok &= np.abs(fit - img).mean(axis=2) <= self.cfg.seed_color_error
        return ok

    @torch.no_grad()
    def enforce_budget(self, protect: int | None = None) -> int:
        """Keep the map within ``max_gaussians`` (0: no budget): drop the least opaque Gaussians, never those of
        keyframe ``protect`` (the one just inserted: its Gaussians have not been fitted yet). Returns how many."""
        cap = self.cfg.max_gaussians
        n = len(self.gmap)
        if cap <= 0 or n <= cap:
            return 0
        score = self.gmap.opacities.detach().clone()
        if protect is not None:
            score[self.gmap.keyframe_ids.to(score.device) == protect] = float("inf")
        drop = torch.topk(score, n - cap, largest=False).indices
        keep = torch.ones(n, dtype=torch.bool, device=score.device)
        keep[drop] = False
        self._max_screen = None
        removed = self.gmap.prune(keep, self._optimizer)
        self.budget_pruned += removed
        return removed

    def growth(self) -> dict:
        """How the map grows: the budget (``max_gaussians``, 0: none) and the Gaussians it pruned, the Gaussians the
        keyframes seeded and the pointmap samples they left out because the map already explained them (totals), and
        the last keyframe's seeding (``candidates``: its pointmap samples with confidence, ``explained``,
        ``seeded``)."""
        return {"max_gaussians": int(self.cfg.max_gaussians), "budget_pruned": int(self.budget_pruned),
                "seeded": int(self.seeded_total), "explained": int(self.explained_total),
                "last_keyframe": dict(self.seeding) or None}

    def add_mapping_frame(self, frame_index: int, image: np.ndarray, T_wc, intrinsics: Intrinsics,
                          valid: np.ndarray | None = None) -> MapView:
        """A non-keyframe training view (no new Gaussians); its id is ``-(frame_index + 1)``."""
        img, intr = _to_map_resolution(image, intrinsics, self.cfg.map_resolution)
        valid = self._valid_mask(image, valid)
        T = np.asarray(T_wc, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError("T_wc must be a finite 4x4 matrix")
        image_t = torch.as_tensor(img, device=self.device).float() / 255.0
        view = MapView(mapping_view_id(frame_index), "mapping", image_t, T, intr, int(frame_index),
                       self._view_mask(valid, intr), self.keyframe_order[-1] if self.keyframe_order else None)
        return self._register(view)

    def update_pose(self, view_id: int, T_wc) -> None:
        """A view moved (bundle adjustment / backend); a keyframe's Gaussians move rigidly (or by Sim(3)) with it."""
        if view_id not in self.views:
            raise KeyError(f"unknown view {view_id}")
        T_new = np.asarray(T_wc, dtype=np.float64)
        if T_new.shape != (4, 4) or not np.isfinite(T_new).all():
            raise ValueError("T_wc must be a finite 4x4 matrix")
        view = self.views[view_id]
        if view.kind == "keyframe":
            self.version += 1
            self.gmap.reanchor_keyframe(view_id, view.T_wc, T_new)
            # the mapping frames tracked against this keyframe move with it (as the frontend's frames do), so their
            # images keep pointing at the Gaussians they were taken of
            D = T_new @ np.linalg.inv(view.T_wc)
            for m in self.views.values():
                if m.kind == "mapping" and m.anchor == view_id:
                    m.T_wc = _rigid(D @ m.T_wc)
        view.T_wc = T_new

    def set_mapping_poses(self, poses: dict[int, np.ndarray]) -> int:
        """Set the mapping frames' poses from {frame index: T_wc} (e.g. the frontend's final trajectory); returns
        how many moved. Keyframes move with :meth:`update_pose` only (their Gaussians move with them)."""
        n = 0
        for v in self.views.values():
            T = poses.get(v.frame_index) if v.kind == "mapping" else None
            if T is not None:
                T = np.asarray(T, dtype=np.float64)
                if T.shape != (4, 4) or not np.isfinite(T).all():
                    raise ValueError(f"mapping frame {v.frame_index}: T_wc must be a finite 4x4 matrix")
                v.T_wc = _rigid(T)
                n += 1
        return n

    def add_loss(self, loss: ExtraLoss) -> None:
        if not isinstance(loss, ExtraLoss):
            raise TypeError("an extra loss needs a name, parameters() and __call__(out, view, gmap)")
        self.extra_losses.append(loss)
        if self._optimizer is not None:
            params = list(loss.parameters())
            if params:
                self._optimizer.add_param_group({"params": params, "lr": getattr(loss, "lr", 1e-3), "name": loss.name})

    # ---------------------------------------------------------------------------------------------------------------
    # optimisation
    @property
    def optimizer(self) -> torch.optim.Optimizer:
        if self._optimizer is None:
            groups = self.gmap.optimizer_param_groups(self.cfg)
            for vid, p in self.exposure.items():
                groups.append({"params": [p], "lr": self.cfg.lr_exposure, "name": f"exposure{vid}"})
            for v in self.views.values():
                if v.pose_delta is not None:
                    groups.append({"params": [v.pose_delta], "lr": self.cfg.lr_pose, "name": f"pose{v.id}"})
            for loss in self.extra_losses:
                params = list(loss.parameters())
                if params:
                    groups.append({"params": params, "lr": getattr(loss, "lr", 1e-3), "name": loss.name})
            self._optimizer = torch.optim.Adam(groups, lr=0.0, eps=1e-15)
        return self._optimizer

    def _window(self) -> list[MapView]:
        kfs = self.keyframe_order
        recent = kfs[-self.cfg.window_keyframes :]
        past = kfs[: -self.cfg.window_keyframes] if len(kfs) > self.cfg.window_keyframes else []
        chosen = recent + self.rng.sample(past, min(self.cfg.random_past_keyframes, len(past)))
        oldest = min((self.views[k].frame_index for k in recent), default=0)
        mapping = [v.id for v in self.views.values() if v.kind == "mapping" and v.frame_index >= oldest]
        return [self.views[i] for i in chosen + mapping]

    def _densify_eligible(self) -> torch.Tensor | None:
        """While frames stream (``densify.recent_only``): the Gaussians of the window's recent keyframes, the only
        ones density control may clone or split -> [N] bool, or None (all)."""
        if not self.cfg.densify.recent_only:
            return None
        recent = self.keyframe_order[-self.cfg.window_keyframes:]
        ids = torch.tensor(recent, dtype=self.gmap.keyframe_ids.dtype, device=self.gmap.keyframe_ids.device)
        return torch.isin(self.gmap.keyframe_ids, ids)

    def _fitted_pose(self, view: MapView):
        """The view's pose for a training step: a tensor with the gradient of its pose delta under refinement."""
        if view.pose_delta is None or not torch.is_grad_enabled():
            return view.pose()
        d = view.pose_delta
        scale = self._pose_scale or 1.0
        step = se3_exp_t(torch.cat([d[:3] * scale, d[3:]]).double())
        return torch.as_tensor(view.pose(), dtype=torch.float64, device=self.device) @ step

    @torch.no_grad()
    def _fold_pose(self, view: MapView) -> None:
        """Move the fitted step into the view's correction and start the next one from zero."""
        d = view.pose_delta
        if d is None or not bool(d.any()):
            return
        xi = d.detach().cpu().double().numpy()
        xi[:3] *= self._pose_scale or 1.0
        view.correction = view.correction @ se3_exp(xi)
        d.zero_()

    def render_view(self, view: MapView, *, features: bool = True, exposure: bool = True) -> RenderOutput:
        out = self.gmap.render(self._fitted_pose(view), view.intrinsics, features=features)
        return self._exposed(out, view) if exposure else out

    def _exposed(self, out: RenderOutput, view: MapView) -> RenderOutput:
        """The render with the view's learned exposure exp(a) c + b applied (none for the gauge keyframe)."""
        if view.id in self.exposure:
            e = self.exposure[view.id]
            out.color = torch.exp(e[0]) * out.color + e[1]
        return out

    def _loss(self, gm: GaussianMap, out: RenderOutput, view: MapView) -> Tensor:
        """The mapping loss of one view's render (see the module docstring)."""
        loss = rgb_loss(out.color, view.image, self.cfg.ssim_lambda, view.valid)
        if self.cfg.isotropic_weight > 0:
            loss = loss + self.cfg.isotropic_weight * isotropic_loss(gm.scales[out.radii > 0])
        for extra in self.extra_losses:
            loss = loss + extra(out, view, gm)
        return loss

    @torch.no_grad()
    def _note_screen_sizes(self, out: RenderOutput, view: MapView) -> None:
        """Keep each rendered Gaussian's largest on-screen radius (the rows the render saw) for pruning."""
        sizes = self._screen_sizes()
        r = out.radii.reshape(-1).to(sizes.dtype) / max(view.intrinsics.width, view.intrinsics.height)
        n = r.shape[0]
        torch.maximum(sizes[:n], r, out=sizes[:n])

    def register(self, image: np.ndarray, T_wc: np.ndarray, intrinsics: Intrinsics, iterations: int = 30,
                 lr: float = 0.002, valid: np.ndarray | None = None, exposure: tuple[float, float] | None = None
                 ) -> tuple[np.ndarray, dict]:
        """Photometric registration of a frame to the map (the map fixed): the pose from ``T_wc`` that best renders
        ``image``, found by Adam on an se(3) step (rotation in radians, translation in units of the first keyframe's
        median depth) at the map resolution, as MonoGS tracks a frame against its map. ``exposure`` (a, b): how the
        frame's colours are rendered (None: identity), not fitted. Returns the refined T_wc (the scale of a Sim(3)
        ``T_wc`` kept) and {"iterations", "loss_start", "loss_end"}. The map is not changed and the frame is not a
        training view; its image is used for its pose only."""
        img, intr = _to_map_resolution(image, intrinsics, self.cfg.map_resolution)
        target = torch.as_tensor(img, device=self.device).float() / 255.0
        mask = self._view_mask(self._valid_mask(image, valid), intr)
        T0 = torch.as_tensor(np.asarray(T_wc, dtype=np.float64), device=self.device)
        delta = torch.zeros(6, dtype=torch.float64, device=self.device, requires_grad=True)
        opt = torch.optim.Adam([delta], lr=lr)
        scale = self._pose_scale or 1.0
        a, b = exposure if exposure is not None else (0.0, 0.0)
        from .render import gsplat_K, render

        g = self.gmap  # detached: the gradient goes to the pose only
        with torch.no_grad():
            params = (g.means.detach(), g.quats.detach(), g.scales.detach(), g.opacities.detach(), g.colors.detach())
            # only the Gaussians in view of the start pose, with a margin of a fifth of the image on every side for
            # the pose's moves: the rest cost projection in every iteration and can never be seen
            m = max(intr.width, intr.height) // 5
            wide = replace(intr, cx=intr.cx + m, cy=intr.cy + m, width=intr.width + 2 * m, height=intr.height + 2 * m)
            Kw = torch.as_tensor(gsplat_K(wide.K), dtype=params[0].dtype, device=self.device)
            seen = render(*params, None, torch.linalg.inv(T0).to(params[0].dtype), Kw, wide.width, wide.height,
                          backend=g.renderer).radii.reshape(-1) > 0
            if bool(seen.any()):
                params = tuple(p[seen] for p in params)
        K = torch.as_tensor(gsplat_K(intr.K), dtype=params[0].dtype, device=self.device)
        losses, best = [], (float("inf"), torch.zeros(6, dtype=torch.float64))
        for _ in range(max(0, int(iterations)) + 1):
            T = T0 @ se3_exp_t(torch.cat([delta[:3] * scale, delta[3:]]))
            out = render(*params, None, torch.linalg.inv(T).to(params[0].dtype), K, intr.width, intr.height,
                         backend=g.renderer)
            loss = rgb_loss(math.exp(a) * out.color + b, target, self.cfg.ssim_lambda, mask)
            value = float(loss.detach())
            losses.append(value)
            if value < best[0]:  # keep the best pose seen: Adam can overshoot on the last steps
                best = (value, delta.detach().clone())
            if len(losses) > iterations:
                break
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        d = best[1].cpu().numpy()
        d[:3] *= scale
        return np.asarray(T_wc, dtype=np.float64) @ se3_exp(d), {
            "iterations": len(losses) - 1, "loss_start": losses[0], "loss_end": best[0]}

    @torch.no_grad()
    def exposure_at(self, frame_index: int) -> tuple[float, float]:
        """(a, b) of exposure(c) = exp(a) c + b for a frame that is not a training view: linear in the frame index
        between the nearest training views before and after it (the first keyframe counts as (0, 0)); the nearest
        one's outside their range. A model of the camera's auto-exposure from the training views only."""
        known = sorted((v.frame_index, self.exposure[v.id].detach().cpu().numpy() if v.id in self.exposure
                        else np.zeros(2)) for v in self.views.values() if v.frame_index >= 0)
        if not known:
            return 0.0, 0.0
        idx = np.array([k for k, _ in known], dtype=np.float64)
        ab = np.stack([e for _, e in known])
        return float(np.interp(frame_index, idx, ab[:, 0])), float(np.interp(frame_index, idx, ab[:, 1]))

    def _screen_sizes(self) -> Tensor:
        """[N] largest on-screen radius / image long side of each Gaussian since the last prune (reset on growth)."""
        if self._max_screen is None or self._max_screen.shape[0] != len(self.gmap):
            self._max_screen = torch.zeros(len(self.gmap), device=self.device)
        return self._max_screen

    def _step(self, view: MapView) -> tuple[float, float]:
        opt = self.optimizer
        want_features = any(True for _ in self.extra_losses)
        out = self.render_view(view, features=want_features)
        if self.densify_enabled and out.means2d is not None:
            out.means2d.retain_grad()
        loss = self._loss(self.gmap, out, view)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        self._fold_pose(view)
        self.iteration += 1
        self._note_screen_sizes(out, view)
        if self.densify_enabled:
            self.density.accumulate(out, view.intrinsics.width, view.intrinsics.height)
        return float(loss.detach()), psnr(out.color.detach(), view.image)

    def step_unlocked(self, lock) -> bool | None:
        """One mapping iteration over the current window whose forward and backward pass run outside ``lock`` (the
        system's map lock), so insertion, renders and queries never wait for them: the view and the map's parameter
        objects are taken under the lock, the gradients computed without it, and the Adam step (with the schedules
        of :meth:`_run`) applied under it, or dropped when an insertion, a re-anchoring or a restore changed the map
        meanwhile. True: a step was made; False: dropped; None: nothing to optimise."""
        with lock:
            views = self._window()
            if not views or len(self.gmap) == 0:
                return None
            view = views[self.rng.randrange(len(views))]
            version, appended, gm, opt = self.version, self.appended, self.gmap.shared(), self.optimizer
            opt.zero_grad(set_to_none=True)
            want_features = any(True for _ in self.extra_losses)
            pose = self._fitted_pose(view)
        try:
            out = self._exposed(gm.render(pose, view.intrinsics, features=want_features), view)
            if self.densify_enabled and out.means2d is not None:
                out.means2d.retain_grad()
            self._loss(gm, out, view).backward()
        except RuntimeError:
            with lock:
                if self.version != version:  # re-anchored in place during the backward pass
                    opt.zero_grad(set_to_none=True)
                    return False
            raise
        with lock:
            if self.version != version or self.views.get(view.id) is not view:
                opt.zero_grad(set_to_none=True)
                return False
            grown = self.appended != appended
            if grown:  # Gaussians were appended meanwhile: the step's gradients go to the rows it saw, zeros after
                from .gaussians import PARAM_NAMES

                for name in PARAM_NAMES:
                    old, new = getattr(gm, name), getattr(self.gmap, name)
                    if new is not old and old.grad is not None:
                        pad = old.grad.new_zeros((new.shape[0] - old.shape[0],) + tuple(old.shape[1:]))
                        new.grad = torch.cat([old.grad, pad])
            opt.step()
            self._fold_pose(view)
            self.iteration += 1
            self._note_screen_sizes(out, view)
            if self.densify_enabled:
                if not grown:  # the densification statistics are per Gaussian of the map as it is now
                    self.density.accumulate(out, view.intrinsics.width, view.intrinsics.height)
                if self.iteration % self.cfg.densify.interval == 0:
                    self.density.step(self.gmap, self._optimizer, self.cfg.prune_opacity, self._densify_eligible())
            if self.iteration % self.cfg.prune_interval == 0:
                self.prune()
        return True

    def _run(self, views: list[MapView], iterations: int, final: bool = False, seconds: float | None = None,
             progress: Callable[[int, int], None] | None = None) -> dict:
        """``iterations`` steps, or fewer when ``seconds`` (a time budget) runs out first; ``progress(done,
        planned)`` after each step."""
        t0 = time.perf_counter()
        if not views or len(self.gmap) == 0 or iterations <= 0:
            return {"iterations": 0, "gaussians": len(self.gmap), "seconds": 0.0}
        losses, psnrs = [], []
        dens = {"cloned": 0, "split": 0, "pruned": 0}
        pruned = 0
        for i in range(iterations):
            if seconds is not None and i > 0 and time.perf_counter() - t0 >= seconds:
                break
            l, p = self._step(views[self.rng.randrange(len(views))])
            if progress is not None:
                progress(i + 1, iterations)
            losses.append(l)
            psnrs.append(p)
            # schedules count the mapper's iterations over all calls (the system calls optimize(1) repeatedly)
            if self.densify_enabled and self.iteration % self.cfg.densify.interval == 0:
                st = self.density.step(self.gmap, self._optimizer, self.cfg.prune_opacity,
                                       None if final else self._densify_eligible())
                dens = {k: dens[k] + st[k] for k in dens}
            if self.iteration % self.cfg.prune_interval == 0:
                pruned += self.prune()
        if final:
            pruned += self.prune()
        tail = max(1, len(losses) // 5)
        return {"iterations": len(losses), "planned_iterations": iterations, "loss": float(np.mean(losses[-tail:])),
                "psnr": float(np.mean(psnrs[-tail:])),
                "gaussians": len(self.gmap), "pruned": pruned, "densify": dens,
                "seconds": round(time.perf_counter() - t0, 3)}

    @torch.no_grad()
    def prune(self) -> int:
        """Drop Gaussians that are near transparent or were rendered larger than ``prune_screen_fraction`` of the
        view's long side (radius) since the last prune. Returns how many were removed."""
        keep = self.gmap.opacities >= self.cfg.prune_opacity
        keep &= self._screen_sizes() <= self.cfg.prune_screen_fraction
        self._max_screen = None
        if bool(keep.all()):
            return 0
        return self.gmap.prune(keep, self._optimizer)

    def optimize(self, iterations: int | None = None) -> dict:
        """Optimise over the current window (``iterations_per_keyframe`` iterations unless told otherwise)."""
        n = self.cfg.iterations_per_keyframe if iterations is None else int(iterations)
        return self._run(self._window(), n)

    def final_refine(self, iterations: int | None = None, seconds: float | None = None,
                     progress: Callable[[int, int], None] | None = None) -> dict:
        """Refine over every keyframe and mapping frame: ``final_iterations`` unless told otherwise, stopped early
        once ``seconds`` have passed (None: no time limit; SlamSystem.finish passes ``final_seconds``)."""
        n = self.cfg.final_iterations if iterations is None else int(iterations)
        return self._run(list(self.views.values()), n, final=True, seconds=seconds, progress=progress)

    # ---------------------------------------------------------------------------------------------------------------
    # checkpoints
    def state_dict(self) -> dict:
        """Tensors and JSON-able values only (no pickle needed): the map, the views, the exposures."""
        views = []
        for v in self.views.values():
            views.append({"id": v.id, "kind": v.kind, "T_wc": v.T_wc.tolist(), "intrinsics": v.intrinsics.to_dict(),
                          "frame_index": v.frame_index, "anchor": v.anchor,
                          "correction": None if v.correction is None else v.correction.tolist()})
        tensors = {f"map.{k}": t for k, t in self.gmap.tensors().items()}
        for v in self.views.values():
            tensors[f"image.{v.id}"] = (v.image.detach().cpu() * 255.0).round().to(torch.uint8)
            if v.valid is not None:
                tensors[f"valid.{v.id}"] = v.valid.detach().cpu().to(torch.uint8)
        for vid, p in self.exposure.items():
            tensors[f"exposure.{vid}"] = p.detach().cpu().clone()
        return {"tensors": tensors, "meta": {"map": self.gmap.metadata(), "views": views,
                                             "keyframe_order": list(self.keyframe_order), "iteration": self.iteration,
                                             "densify_enabled": self.densify_enabled,
                                             "pose_scale": self._pose_scale,
                                             "growth": {"budget_pruned": self.budget_pruned,
                                                        "seeded": self.seeded_total,
                                                        "explained": self.explained_total,
                                                        "last_keyframe": self.seeding}}}

    def load_state_dict(self, state: dict) -> None:
        tensors, meta = state["tensors"], state["meta"]
        gm = GaussianMap(int(meta["map"]["feature_dim"]), self.device)
        gm.load_tensors({k[4:]: t for k, t in tensors.items() if k.startswith("map.")}, meta["map"])
        gm.renderer = self.cfg.renderer
        self.gmap = gm
        self.views, self.exposure = {}, {}
        self._optimizer = None
        for v in meta["views"]:
            img = tensors[f"image.{v['id']}"].to(self.device).float() / 255.0
            view = MapView(int(v["id"]), v["kind"], img, np.asarray(v["T_wc"], dtype=np.float64),
                           Intrinsics.from_dict(v["intrinsics"]), int(v.get("frame_index", -1)))
            view.anchor = v.get("anchor")
            if v.get("correction") is not None:
                view.correction = np.asarray(v["correction"], dtype=np.float64)
            if f"valid.{v['id']}" in tensors:
                view.valid = tensors[f"valid.{v['id']}"].to(self.device).bool()
            self.views[view.id] = view
            key = f"exposure.{view.id}"
            if key in tensors:
                self.exposure[view.id] = torch.nn.Parameter(tensors[key].to(self.device).clone())
        self.keyframe_order = [int(k) for k in meta["keyframe_order"]]
        self._pose_scale = meta.get("pose_scale")
        self.version += 1
        for view in list(self.views.values()):
            self._register(view)  # pose deltas (and nothing else: the exposures are loaded) for the restored views
        self.iteration = int(meta.get("iteration", 0))
        self.densify_enabled = bool(meta.get("densify_enabled", self.densify_enabled))
        growth = meta.get("growth") or {}  # absent in checkpoints older than the counters
        self.budget_pruned = int(growth.get("budget_pruned", 0))
        self.seeded_total = int(growth.get("seeded", 0))
        self.explained_total = int(growth.get("explained", 0))
        self.seeding = dict(growth.get("last_keyframe") or {})
