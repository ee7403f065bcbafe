"""The Gaussian map: one 3D Gaussian per kept pointmap pixel, with a learnable semantic feature.

Stored parameters (gsplat's conventions): ``means`` [N, 3] world, ``quats`` [N, 4] wxyz (unnormalised),
``log_scales`` [N, 3], ``logit_opacities`` [N], ``colors`` [N, 3] RGB (plain values, no SH), ``features`` [N, d], plus
``keyframe_ids`` [N] (the keyframe each Gaussian came from, -1 for none) used to re-anchor Gaussians when the backend
moves a keyframe.

Structural edits (add, prune, densify) replace the parameters; pass the optimiser that holds them and its Adam
moments are carried over (rows kept, zeros for new rows), so training continues where it was.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from ..camera import Intrinsics
from ..config import MappingConfig
from ..lie import inv_pose
from .render import RenderOutput, gsplat_K, render

PARAM_NAMES = ("means", "quats", "log_scales", "logit_opacities", "colors", "features")


def _as_tensor(x, dtype=torch.float32, device="cpu") -> Tensor:
    if isinstance(x, Tensor):
        return x.detach().to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def _check_pose(T, name: str = "T_wc") -> np.ndarray:
    T = np.asarray(T.detach().cpu().numpy() if isinstance(T, Tensor) else T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    return T


def _quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of wxyz quaternions, broadcast: [..., 4] x [..., 4] -> [..., 4]."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def _rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> wxyz (w >= 0)."""
    from ..lie import rotmat_to_quat_wxyz

    return np.asarray(rotmat_to_quat_wxyz(R), dtype=np.float64)


def voxel_keys(points: Tensor, voxel: float) -> Tensor:
    """[M, 3] -> [M] int64 key of each point's voxel (21 bits per axis, enough for +-1e6 voxels)."""
    v = torch.floor(points / voxel).long() + (1 << 20)
    v = v.clamp(0, (1 << 21) - 1)
    return (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]


class GaussianMap(nn.Module):
    """The 3D Gaussian map (see the module docstring for the stored parameters)."""

    def __init__(self, feature_dim: int = 16, device: str | torch.device = "cpu"):
        super().__init__()
        if feature_dim < 0:
            raise ValueError(f"feature_dim must be >= 0, got {feature_dim}")
        self.feature_dim = int(feature_dim)
        self.device = torch.device(device)
        self.spatial_scale = 1.0  # scene extent used to scale the positional learning rate (set by the first add)
        self.renderer: str = "auto"
        z = lambda *s: nn.Parameter(torch.zeros(*s, device=self.device))
        self.means, self.quats, self.log_scales = z(0, 3), z(0, 4), z(0, 3)
        self.logit_opacities, self.colors, self.features = z(0), z(0, 3), z(0, self.feature_dim)
        self.register_buffer("keyframe_ids", torch.zeros(0, dtype=torch.long, device=self.device))
        # new Gaussians get a small random semantic feature: zero is a fixed point of the contrastive loss (its
        # gradient through <F_p1, F_p2> vanishes), so the symmetry must be broken at creation
        self._feature_gen = torch.Generator(device="cpu").manual_seed(0)
        self.feature_init_std = 0.01  # only breaks the symmetry; the learned signal dominates within a few steps

    def __len__(self) -> int:
        return int(self.means.shape[0])

    # ---------------------------------------------------------------------------------------------------------------
    # activated views
    @property
    def scales(self) -> Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> Tensor:
        return torch.sigmoid(self.logit_opacities)

    def param_dict(self) -> dict[str, nn.Parameter]:
        return {name: getattr(self, name) for name in PARAM_NAMES}

    # ---------------------------------------------------------------------------------------------------------------
    # structural edits
    def _edit(self, fn: Callable[[str, Tensor, bool], Tensor], optimizer: torch.optim.Optimizer | None) -> None:
        """Replace every parameter by ``fn(name, tensor, is_state)``; Adam moments go through ``fn`` too."""
        for name in PARAM_NAMES:
            old = getattr(self, name)
            new = nn.Parameter(fn(name, old.detach(), False).contiguous())
            if optimizer is not None:
                for group in optimizer.param_groups:
                    for i, p in enumerate(group["params"]):
                        if p is old:
                            state = optimizer.state.pop(old, None)
                            group["params"][i] = new
                            if state:
                                for k, v in state.items():
                                    if isinstance(v, Tensor) and v.shape == old.shape:
                                        state[k] = fn(name, v, True).contiguous()
                                optimizer.state[new] = state
            setattr(self, name, new)

    def append(self, means: Tensor, quats: Tensor, log_scales: Tensor, logit_opacities: Tensor, colors: Tensor,
               features: Tensor, keyframe_ids: Tensor, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Add raw (stored-form) parameters; shapes [M, 3], [M, 4], [M, 3], [M], [M, 3], [M, d], [M]."""
        extra = {"means": means, "quats": quats, "log_scales": log_scales, "logit_opacities": logit_opacities,
                 "colors": colors, "features": features}
        m = means.shape[0]
        for k, v in extra.items():
            if v.shape[0] != m:
                raise ValueError(f"append: {k} has {v.shape[0]} rows, means has {m}")
        if features.shape[1] != self.feature_dim:
            raise ValueError(f"append: features have dim {features.shape[1]}, map has {self.feature_dim}")

        def fn(name, t, is_state):
            add = extra[name].to(device=t.device, dtype=t.dtype)
            return torch.cat([t, torch.zeros_like(add) if is_state else add])

        self._edit(fn, optimizer)
        self.keyframe_ids = torch.cat([self.keyframe_ids, keyframe_ids.to(self.keyframe_ids)])

    def prune(self, keep_mask: Tensor, optimizer: torch.optim.Optimizer | None = None) -> int:
        """Keep the Gaussians where ``keep_mask`` [N] bool is True; returns how many were removed."""
        keep = _as_tensor(keep_mask, dtype=torch.bool, device=self.device)
        if keep.shape != (len(self),):
            raise ValueError(f"keep_mask must have shape [{len(self)}], got {list(keep.shape)}")
        self._edit(lambda name, t, s: t[keep], optimizer)
        self.keyframe_ids = self.keyframe_ids[keep]
        return int((~keep).sum())

    def add_from_pointmap(
        self,
        points: np.ndarray | Tensor,  # [M, 3] world
        colors: np.ndarray | Tensor,  # [M, 3] in [0, 1]
        confidence: np.ndarray | Tensor,  # [M]
        keyframe: int,
        *,
        cam_center: np.ndarray | Tensor,  # [3] world position of the camera that saw the points
        focal: float,
        conf_threshold: float = 0.0,
        voxel_size: float | None = None,
        init_opacity: float = 0.5,
        init_scale: float = 1.0,
        optimizer: torch.optim.Optimizer | None = None,
    ) -> int:
        """One isotropic Gaussian per kept point; returns the number added.

        Kept: confidence > ``conf_threshold``, finite, and not in a voxel that an existing Gaussian already occupies.
        Initial scale: ``init_scale`` pixel footprints at the point, ``init_scale |p - cam_center| / focal``.
        ``voxel_size`` None (or 0) takes the median footprint of the new points.
        """
        pts = _as_tensor(points, device=self.device)
        col = _as_tensor(colors, device=self.device)
        conf = _as_tensor(confidence, device=self.device).reshape(-1)
        centre = _as_tensor(cam_center, device=self.device).reshape(-1)
        if pts.dim() != 2 or pts.shape[1] != 3 or col.shape != pts.shape or conf.shape[0] != pts.shape[0]:
            raise ValueError(f"points [M,3], colors [M,3], confidence [M] expected, got {list(pts.shape)}, "
                             f"{list(col.shape)}, {list(conf.shape)}")
        if centre.shape != (3,) or not torch.isfinite(centre).all():
            raise ValueError("cam_center must be a finite [3] vector")
        if not (math.isfinite(focal) and focal > 0):
            raise ValueError(f"focal must be positive, got {focal}")
        if not 0.0 < init_opacity < 1.0:
            raise ValueError(f"init_opacity must be in (0, 1), got {init_opacity}")
        keep = (conf > conf_threshold) & torch.isfinite(pts).all(dim=1) & torch.isfinite(col).all(dim=1)
        dist = (pts - centre).norm(dim=1)
        keep &= dist > 1e-6
        pts, col, dist = pts[keep], col[keep].clamp(0.0, 1.0), dist[keep]
        if pts.shape[0] == 0:
            return 0
        footprint = dist / focal
        if not (math.isfinite(init_scale) and init_scale > 0):
            raise ValueError(f"init_scale must be positive, got {init_scale}")
        voxel = float(voxel_size) if voxel_size else float(footprint.median())
        if len(self) > 0 and voxel > 0:
            occupied = voxel_keys(self.means.detach(), voxel)
            fresh = ~torch.isin(voxel_keys(pts, voxel), occupied)
            pts, col, footprint = pts[fresh], col[fresh], footprint[fresh]
        m = pts.shape[0]
        if m == 0:
            return 0
        if len(self) == 0:
            self.spatial_scale = float(dist.median())
        quats = torch.zeros(m, 4, device=self.device)
        quats[:, 0] = 1.0
        logit = math.log(init_opacity / (1.0 - init_opacity))
        log_scales = torch.log(footprint * init_scale)[:, None].repeat(1, 3)
        self.append(pts, quats, log_scales, torch.full((m,), logit, device=self.device), col, (torch.randn(m, self.feature_dim, generator=self._feature_gen)
                          * self.feature_init_std).to(self.device),
                    torch.full((m,), int(keyframe), dtype=torch.long), optimizer)
        return m

    @torch.no_grad()
    def reanchor_keyframe(self, keyframe: int, T_old_wc, T_new_wc) -> int:
        """Move the Gaussians of ``keyframe`` rigidly (or by a similarity) with it: x' = T_new T_old^-1 x.

        The rotation part turns each Gaussian's orientation, a Sim(3) scale multiplies its scales. Returns the count.
        """
        T_old, T_new = _check_pose(T_old_wc, "T_old_wc"), _check_pose(T_new_wc, "T_new_wc")
        D = T_new @ inv_pose(T_old)
        sel = self.keyframe_ids == int(keyframe)
        k = int(sel.sum())
        if k == 0:
            return 0
        s = float(np.cbrt(np.linalg.det(D[:3, :3])))
        if not (math.isfinite(s) and s > 0):
            raise ValueError("re-anchoring transform must have a positive determinant")
        R = D[:3, :3] / s
        Dt = torch.as_tensor(D, dtype=self.means.dtype, device=self.device)
        self.means[sel] = self.means[sel] @ Dt[:3, :3].T + Dt[:3, 3]
        q = torch.as_tensor(_rotmat_to_quat(R), dtype=self.quats.dtype, device=self.device)
        self.quats[sel] = _quat_mul(q[None], self.quats[sel])
        self.log_scales[sel] = self.log_scales[sel] + math.log(s)
        return k

    # ---------------------------------------------------------------------------------------------------------------
    # rendering
    def render(self, T_wc, intrinsics: Intrinsics, *, features: bool = True, background: Tensor | None = None,
               backend: str | None = None, near: float = 0.01, far: float = 100.0) -> RenderOutput:
        """Render the map from a camera ``T_wc`` [4, 4] (camera-to-world; a Tensor keeps the graph for pose gradients).

        ``intrinsics`` uses the OpenCV pixel convention of :mod:`omgs_engine.camera`; it is converted to gsplat's.
        """
        if isinstance(T_wc, Tensor) and T_wc.requires_grad:
            T = T_wc.to(self.means)
            if T.shape != (4, 4) or not torch.isfinite(T).all():
                raise ValueError("T_wc must be a finite 4x4 matrix")
            viewmat = torch.linalg.inv(T)
        else:
            viewmat = torch.as_tensor(inv_pose(_check_pose(T_wc)), dtype=self.means.dtype, device=self.device)
        K = torch.as_tensor(gsplat_K(intrinsics.K), dtype=self.means.dtype, device=self.device)
        bg = None if background is None else _as_tensor(background, self.means.dtype, self.device)
        feats = self.features if (features and self.feature_dim > 0) else None
        return render(self.means, self.quats, self.scales, self.opacities, self.colors, feats, viewmat, K,
                      intrinsics.width, intrinsics.height, near=near, far=far, background=bg,
                      backend=backend or self.renderer)

    # ---------------------------------------------------------------------------------------------------------------
    # optimisation
    def optimizer_param_groups(self, cfg: MappingConfig) -> list[dict]:
        """One Adam group per parameter, named, with its learning rate (positions scaled by the scene extent)."""
        lrs = {"means": cfg.lr_means * self.spatial_scale, "quats": cfg.lr_quats, "log_scales": cfg.lr_scales,
               "logit_opacities": cfg.lr_opacities, "colors": cfg.lr_colors, "features": cfg.lr_features}
        return [{"params": [getattr(self, name)], "lr": lrs[name], "name": name} for name in PARAM_NAMES]

    # ---------------------------------------------------------------------------------------------------------------
    # copies and persistence
    def shared(self) -> GaussianMap:
        """A map holding the same parameter objects (gradients reach them), not the attributes: an insertion or a
        prune that replaces this map's parameters leaves it as it was. For a mapping step outside the map lock."""
        out = GaussianMap(self.feature_dim, self.device)
        for name in PARAM_NAMES:
            setattr(out, name, getattr(self, name))
        out.keyframe_ids = self.keyframe_ids
        out.spatial_scale, out.renderer = self.spatial_scale, self.renderer
        return out

    def snapshot(self) -> GaussianMap:
        """A detached copy (no gradients, no optimiser) for readers while mapping goes on."""
        out = GaussianMap(self.feature_dim, self.device)
        with torch.no_grad():
            for name in PARAM_NAMES:
                setattr(out, name, nn.Parameter(getattr(self, name).detach().clone(), requires_grad=False))
            out.keyframe_ids = self.keyframe_ids.clone()
        out.spatial_scale, out.renderer = self.spatial_scale, self.renderer
        return out

    def tensors(self) -> dict[str, Tensor]:
        out = {name: getattr(self, name).detach().cpu().contiguous() for name in PARAM_NAMES}
        out["keyframe_ids"] = self.keyframe_ids.cpu().contiguous()
        return out

    def metadata(self) -> dict:
        return {"format": "omgs-gaussians", "version": 1, "feature_dim": self.feature_dim, "count": len(self),
                "spatial_scale": self.spatial_scale}

    def load_tensors(self, tensors: dict[str, Tensor], meta: dict | None = None) -> None:
        """Replace the contents by stored tensors (as ``tensors()`` gives); shapes are checked."""
        n = tensors["means"].shape[0]
        want = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "logit_opacities": (n,), "colors": (n, 3),
                "features": (n, self.feature_dim), "keyframe_ids": (n,)}
        for k, shape in want.items():
            if k not in tensors or tuple(tensors[k].shape) != shape:
                got = None if k not in tensors else list(tensors[k].shape)
                raise ValueError(f"stored map: {k} should have shape {list(shape)}, got {got}")
            if k != "keyframe_ids" and not torch.isfinite(tensors[k]).all():
                raise ValueError(f"stored map: {k} contains NaN or inf")
        for name in PARAM_NAMES:
            setattr(self, name, nn.Parameter(tensors[name].to(self.device, torch.float32).clone()))
        self.keyframe_ids = tensors["keyframe_ids"].to(self.device, torch.long).clone()
        if meta:
            self.spatial_scale = float(meta.get("spatial_scale", self.spatial_scale))

    def save(self, directory: str | Path) -> Path:
        """Write ``gaussians.safetensors`` and ``gaussians.json`` into ``directory``."""
        from safetensors.torch import save_file

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        save_file(self.tensors(), str(d / "gaussians.safetensors"))
        (d / "gaussians.json").write_text(json.dumps(self.metadata(), indent=1))
        return d

    @classmethod
    def load(cls, directory: str | Path, device: str | torch.device = "cpu") -> GaussianMap:
        from safetensors.torch import load_file

        d = Path(directory)
        meta_path, data_path = d / "gaussians.json", d / "gaussians.safetensors"
        if not meta_path.is_file() or not data_path.is_file():
            raise FileNotFoundError(f"no saved Gaussian map in {d}")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != "omgs-gaussians":
            raise ValueError(f"{meta_path} is not an omgs Gaussian map")
        out = cls(int(meta["feature_dim"]), device)
        out.load_tensors(load_file(str(data_path)), meta)
        return out
