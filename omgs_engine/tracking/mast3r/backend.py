"""The keyframe graph and its global optimisation (MASt3R-SLAM, Sec. 3.4), plus retrieval for loops and relocalisation.

Each edge (i, j) holds two directed pixel associations found by symmetric matching: for every pixel of keyframe j the
matched pixel of keyframe i (and the reverse), with validity and the match confidence q = sqrt(Q_i Q_j). The
optimiser minimises, over all directed associations a -> b, the Huber-robust ray(+distance) error in camera b

    r = rd(X_b) - rd(T_b^-1 T_a X_a[idx])

over the Sim(3) world poses of all keyframes with the first one fixed (gauge and scale), by Gauss-Newton on the
left-perturbed poses T <- exp(xi) T with the dense (7N x 7N) normal equations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ...lie import sim3_exp_t
from .tracker import huber_weight, point_jacobian, ray_dist, transform_points

__all__ = ["Edge", "KeyframeGraph", "pooled_descriptor", "retrieve"]


@dataclass
class Edge:
    """Associations between keyframes i and j (ids). ``idx_j2i[p]`` is the linear pixel of i matched to pixel p of j.

    idx_j2i, valid_j, q_j: [HW] (indexed by j's pixels); idx_i2j, valid_i, q_i: [HW] (indexed by i's pixels).
    """

    i: int
    j: int
    idx_j2i: torch.Tensor
    valid_j: torch.Tensor
    q_j: torch.Tensor
    idx_i2j: torch.Tensor
    valid_i: torch.Tensor
    q_i: torch.Tensor

    def match_fraction(self, q_min: float) -> float:
        """min over both directions of the fraction of valid, confident matches."""
        fj = float((self.valid_j & (self.q_j > q_min)).float().mean())
        fi = float((self.valid_i & (self.q_i > q_min)).float().mean())
        return min(fi, fj)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"ij": np.array([self.i, self.j], np.int64), "idx_j2i": self.idx_j2i.cpu().numpy().astype(np.int32),
                "valid_j": self.valid_j.cpu().numpy(), "q_j": self.q_j.cpu().numpy().astype(np.float32),
                "idx_i2j": self.idx_i2j.cpu().numpy().astype(np.int32), "valid_i": self.valid_i.cpu().numpy(),
                "q_i": self.q_i.cpu().numpy().astype(np.float32)}

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray], device: str | torch.device = "cpu") -> Edge:
        t = {k: torch.as_tensor(np.asarray(v), device=device) for k, v in d.items() if k != "ij"}
        return cls(int(d["ij"][0]), int(d["ij"][1]), t["idx_j2i"].long(), t["valid_j"].bool(), t["q_j"].float(),
                   t["idx_i2j"].long(), t["valid_i"].bool(), t["q_i"].float())


class KeyframeGraph:
    """Edges between keyframes and the global Gauss-Newton over their Sim(3) poses."""

    def __init__(self, sigma_ray: float = 0.003, sigma_dist: float = 10.0, huber: float = 1.345,
                 q_min: float = 1.5, c_min: float = 0.0, use_distance: bool = True):
        self.edges: list[Edge] = []
        self.sigma_ray, self.sigma_dist, self.huber = sigma_ray, sigma_dist, huber
        self.q_min, self.c_min, self.use_distance = q_min, c_min, use_distance

    def add(self, edge: Edge) -> None:
        self.edges.append(edge)

    def has_edge(self, i: int, j: int) -> bool:
        return any({e.i, e.j} == {i, j} for e in self.edges)

    def neighbours(self, k: int) -> set[int]:
        return {e.j if e.i == k else e.i for e in self.edges if k in (e.i, e.j)}

    def _directed(self):
        for e in self.edges:
            yield e.i, e.j, e.idx_j2i, e.valid_j, e.q_j  # reference a=i (indexed), residual in b=j
            yield e.j, e.i, e.idx_i2j, e.valid_i, e.q_i

    def optimise(self, poses: dict[int, np.ndarray], points: dict[int, torch.Tensor], confs: dict[int, torch.Tensor],
                 fixed: int, iterations: int = 10, step_tol: float = 1e-8, max_points: int = 1 << 21
                 ) -> tuple[dict[int, np.ndarray], float]:
        """Gauss-Newton over all keyframe poses in the graph, all directed edges batched (chunks of ``max_points``).

        poses: id -> [4, 4] Sim(3) T_wc. points: id -> [HW, 3] canonical camera-frame pointmap. confs: id -> [HW]
        average confidence. ``fixed``: the id held constant. Returns (new poses for every id in ``poses``, final cost).
        """
        ids = sorted(poses)
        if fixed not in poses:
            raise ValueError(f"fixed keyframe {fixed} has no pose")
        pos = {k: n for n, k in enumerate(ids)}
        directed = [d for d in self._directed() if d[0] in pos and d[1] in pos]
        if len(ids) < 2 or not directed:
            return dict(poses), 0.0
        dev = next(iter(points.values())).device
        dt = torch.float64
        N = len(ids)
        T = torch.stack([torch.as_tensor(poses[k], dtype=dt, device=dev) for k in ids])  # [N, 4, 4]
        Xs = torch.stack([points[k].to(dt) for k in ids])  # [N, HW, 3]
        Cs = torch.stack([confs[k].to(dt) for k in ids])  # [N, HW]
        rd_s = ray_dist(Xs)[0]
        HW = Xs.shape[1]
        step = max(1, max_points // max(HW, 1))
        chunks = []  # per chunk of directed edges: a, b [e]; idx [e, HW]; sqrt(q) masked by validity [e, HW] (float32)
        for s0 in range(0, len(directed), step):
            part = directed[s0: s0 + step]
            a = torch.tensor([pos[d[0]] for d in part], device=dev)
            b = torch.tensor([pos[d[1]] for d in part], device=dev)
            idx = torch.stack([d[2] for d in part]).to(dev)
            q = torch.stack([d[4] for d in part]).to(dev, torch.float32)
            ok = torch.stack([d[3] for d in part]).to(dev) & (q > self.q_min)
            ok &= (Cs[b] > self.c_min) & (torch.gather(Cs[a], 1, idx) > self.c_min)
            chunks.append((a, b, idx, ok.float() * q.clamp_min(0).sqrt()))
        free = torch.tensor([n for n, k in enumerate(ids) if k != fixed], device=dev)
        cost = 0.0
        for _ in range(iterations):
            H4 = torch.zeros(N, N, 7, 7, dtype=dt, device=dev)
            g = torch.zeros(N, 7, dtype=dt, device=dev)
            cost = 0.0
            Tinv = torch.linalg.inv(T)
            for ea, eb, idx, m in chunks:
                Ta, Tbi = T[ea], Tinv[eb]
                Xa = torch.gather(Xs[ea], 1, idx[..., None].expand(-1, -1, 3))  # [e, HW, 3]
                w = Xa @ Ta[:, :3, :3].transpose(1, 2) + Ta[:, None, :3, 3]  # world points
                p = w @ Tbi[:, :3, :3].transpose(1, 2) + Tbi[:, None, :3, 3]
                rd_p, drd = ray_dist(p, jacobian=True)
                r = rd_s[eb] - rd_p  # [e, HW, 4]
                Ja = -drd @ (Tbi[:, None, :3, :3] @ point_jacobian(w))  # dr / d xi_a; dr / d xi_b = -Ja
                md = m.to(dt)
                si = torch.stack([md / self.sigma_ray] * 3 + [md / self.sigma_dist * float(self.use_distance)], -1)
                wt = si * huber_weight(si * r, self.huber).sqrt()
                Aw = wt[..., None] * Ja
                bw = wt * r
                Haa = torch.einsum("ehik,ehil->ekl", Aw, Aw)
                ga = torch.einsum("ehik,ehi->ek", Aw, bw)
                cost += 0.5 * float((bw * bw).sum())
                for u, v, sgn in ((ea, ea, 1.0), (ea, eb, -1.0), (eb, ea, -1.0), (eb, eb, 1.0)):
                    H4.index_put_((u, v), sgn * Haa, accumulate=True)
                g.index_add_(0, ea, ga)
                g.index_add_(0, eb, -ga)
            H = H4[free][:, free].permute(0, 2, 1, 3).reshape(7 * len(free), 7 * len(free))
            gf = g[free].reshape(-1)
            n = H.shape[0]
            H = H + torch.eye(n, dtype=dt, device=dev) * (1e-6 + 1e-9 * H.diagonal().abs().mean())
            xi = -torch.linalg.solve(H, gf).view(-1, 7)
            T = T.clone()
            T[free] = sim3_exp_t(xi) @ T[free]
            if float(xi.norm()) < step_tol:
                break
        out = {k: T[pos[k]].cpu().numpy() for k in ids}
        for k, v in out.items():
            if not np.all(np.isfinite(v)):
                raise FloatingPointError(f"global optimisation diverged (keyframe {k})")
        return out, cost

    def optimise_reference(self, poses: dict[int, np.ndarray], points: dict[int, torch.Tensor], confs: dict[int, torch.Tensor],
                 fixed: int, iterations: int = 10, step_tol: float = 1e-8) -> tuple[dict[int, np.ndarray], float]:
        """The same Gauss-Newton as :meth:`optimise`, one directed edge at a time (the simple, obviously right
        version, kept as the test oracle of the batched one)."""
        ids = sorted(poses)
        if fixed not in poses:
            raise ValueError(f"fixed keyframe {fixed} has no pose")
        free = [k for k in ids if k != fixed]
        col = {k: n for n, k in enumerate(free)}
        if not free or not self.edges:
            return dict(poses), 0.0
        dev = next(iter(points.values())).device
        dt = torch.float64
        T = {k: torch.as_tensor(poses[k], dtype=dt, device=dev) for k in ids}
        X = {k: points[k].to(dt) for k in ids}
        rd_cache = {k: ray_dist(X[k])[0] for k in ids}
        n = 7 * len(free)
        cost = 0.0
        for _ in range(iterations):
            H = torch.zeros(n, n, dtype=dt, device=dev)
            g = torch.zeros(n, dtype=dt, device=dev)
            cost = 0.0
            for a, b, idx, valid, q in self._directed():
                if a not in T or b not in T:
                    continue
                ok = valid & (q > self.q_min) & (confs[b] > self.c_min) & (confs[a][idx] > self.c_min)
                sel = ok.nonzero().squeeze(-1)
                if sel.numel() < 4:
                    continue
                Xa = X[a][idx[sel]]
                w_pt = transform_points(T[a], Xa)  # world points
                Tb_inv = torch.linalg.inv(T[b])
                p = transform_points(Tb_inv, w_pt)
                rd_p, drd = ray_dist(p, jacobian=True)
                r = rd_cache[b][sel] - rd_p  # [M, 4]
                Jw = Tb_inv[:3, :3] @ point_jacobian(w_pt)  # dp / d xi_a = (sR_b)^-1 [I, -[w]x, w]
                Ja = -drd @ Jw  # dr / d xi_a; dr / d xi_b = -Ja
                m = q[sel].to(dt).sqrt()
                s = torch.stack([m / self.sigma_ray] * 3 + [m / self.sigma_dist * float(self.use_distance)], -1)
                w = s * huber_weight(s * r, self.huber).sqrt()
                A = (w[..., None] * Ja).reshape(-1, 7)
                bvec = (w * r).reshape(-1)
                Haa = A.T @ A
                ga = A.T @ bvec
                cost += 0.5 * float((bvec * bvec).sum())
                for u, su in ((a, 1.0), (b, -1.0)):
                    if u not in col:
                        continue
                    cu = 7 * col[u]
                    g[cu: cu + 7] += su * ga
                    for v, sv in ((a, 1.0), (b, -1.0)):
                        if v in col:
                            cv = 7 * col[v]
                            H[cu: cu + 7, cv: cv + 7] += su * sv * Haa
            H = H + torch.eye(n, dtype=dt, device=dev) * (1e-6 + 1e-9 * H.diagonal().abs().mean())
            xi = -torch.linalg.solve(H, g).view(-1, 7)
            for k, c in col.items():
                T[k] = sim3_exp_t(xi[c]) @ T[k]
            if float(xi.norm()) < step_tol:
                break
        out = {k: T[k].cpu().numpy() for k in ids}
        for k, v in out.items():
            if not np.all(np.isfinite(v)):
                raise FloatingPointError(f"global optimisation diverged (keyframe {k})")
        return out, cost

    def state_dict(self) -> dict:
        return {"edges": [e.to_arrays() for e in self.edges]}

    def load_state_dict(self, state: dict, device: str | torch.device = "cpu") -> None:
        self.edges = [Edge.from_arrays(d, device) for d in state.get("edges", [])]


def pooled_descriptor(feat: torch.Tensor) -> torch.Tensor:
    """Encoder tokens [N, C] (or [1, N, C]) -> a unit global descriptor [C] (mean-pooled, centred, L2-normalised)."""
    f = feat.reshape(-1, feat.shape[-1]).float()
    f = f - f.mean(-1, keepdim=True)  # remove the per-token offset common to all images
    v = f.mean(0)
    return v / v.norm().clamp_min(1e-12)


def retrieve(query: torch.Tensor, database: dict[int, torch.Tensor], k: int, min_similarity: float,
             exclude: set[int] | None = None) -> list[tuple[int, float]]:
    """Top-k keyframes by cosine similarity of pooled descriptors, above ``min_similarity``, best first."""
    exclude = exclude or set()
    cands = [(kid, float(query @ d)) for kid, d in database.items() if kid not in exclude]
    cands.sort(key=lambda t: -t[1])
    return [(kid, s) for kid, s in cands[:k] if s >= min_similarity]
