"""3DGS adaptive density control: clone / split by accumulated view-space positional gradient, prune.

For sparse initialisations (the classical frontend's triangulated points); off on the MASt3R path (the paper's
setting). Gradients of the projected centres are taken in pixels and converted to NDC units (x W/2, y H/2, as gsplat's
default strategy does) so that the 3DGS threshold 0.0002 applies.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..config import DensifyConfig
from ..lie import quat_wxyz_to_rotmat_t
from .gaussians import GaussianMap
from .render import RenderOutput


class DensityControl:
    def __init__(self, cfg: DensifyConfig):
        self.cfg = cfg
        self.grad_sum: Tensor | None = None
        self.count: Tensor | None = None

    def reset(self, n: int, device) -> None:
        self.grad_sum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)

    @torch.no_grad()
    def accumulate(self, out: RenderOutput, width: int, height: int) -> None:
        """After backward: add |d loss / d means2d| (NDC) of the Gaussians visible in ``out``."""
        if out.means2d is None or out.means2d.grad is None or out.radii is None:
            return
        g = out.means2d.grad.reshape(-1, 2).clone()
        n = g.shape[0]
        if self.grad_sum is None or self.grad_sum.shape[0] != n:
            self.reset(n, g.device)
        g[:, 0] *= width / 2.0
        g[:, 1] *= height / 2.0
        vis = out.radii.reshape(-1) > 0
        self.grad_sum[vis] += g[vis].norm(dim=-1)
        self.count[vis] += 1

    @torch.no_grad()
    def step(self, gmap: GaussianMap, optimizer=None, prune_opacity: float = 0.005,
             eligible: Tensor | None = None) -> dict:
        """Clone small / split large high-gradient Gaussians (only the ``eligible`` ones [N] bool, when given),
        prune transparent ones. Returns the counts."""
        n = len(gmap)
        if self.grad_sum is None or self.grad_sum.shape[0] != n or n == 0:
            self.reset(n, gmap.means.device)
            return {"cloned": 0, "split": 0, "pruned": 0}
        avg = self.grad_sum / self.count.clamp_min(1)
        hot = avg >= self.cfg.grad_threshold
        if eligible is not None:
            hot &= eligible
        big = gmap.scales.max(dim=1).values > self.cfg.percent_dense * gmap.spatial_scale
        room = max(0, self.cfg.max_gaussians - n)
        clone = hot & ~big
        split = hot & big
        if int(clone.sum()) + 2 * int(split.sum()) > room:  # keep the strongest gradients under the cap
            order = torch.argsort(avg, descending=True)
            allowed = torch.zeros_like(hot)
            cost = torch.where(split, 2, 1)[order] * hot[order]
            allowed[order[torch.cumsum(cost, 0) <= room]] = True
            clone &= allowed
            split &= allowed
        n_clone, n_split = int(clone.sum()), int(split.sum())
        if n_clone:
            p = {k: v.detach()[clone] for k, v in gmap.param_dict().items()}
            gmap.append(p["means"], p["quats"], p["log_scales"], p["logit_opacities"], p["colors"], p["features"],
                        gmap.keyframe_ids[clone], optimizer)
        if n_split:
            idx = torch.nonzero(split).squeeze(1)
            p = {k: v.detach()[idx].repeat(2, *([1] * (v.dim() - 1))) for k, v in gmap.param_dict().items()}
            R = quat_wxyz_to_rotmat_t(p["quats"])
            s = torch.exp(p["log_scales"])
            offset = (R @ (torch.randn_like(s) * s)[:, :, None]).squeeze(-1)
            gmap.append(p["means"] + offset, p["quats"], p["log_scales"] - torch.log(torch.tensor(1.6)),
                        p["logit_opacities"], p["colors"], p["features"], gmap.keyframe_ids[idx].repeat(2), optimizer)
        keep = torch.ones(len(gmap), dtype=torch.bool, device=gmap.means.device)
        keep[: split.shape[0]] &= ~split
        keep &= gmap.opacities.detach() >= prune_opacity
        pruned = int((~keep).sum()) - n_split
        gmap.prune(keep, optimizer)
        self.reset(len(gmap), gmap.means.device)
        return {"cloned": n_clone, "split": n_split, "pruned": pruned}
