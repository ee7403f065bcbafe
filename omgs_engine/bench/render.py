"""``omgs bench render``: forward / backward time and peak memory of the renderer on random scenes.

The scene: N Gaussians placed uniformly over the image at depths U[2, 8] (a 60 degree horizontal field of view),
random rotations, log-normal anisotropic scales around depth / f (about one pixel sigma, as a map with one Gaussian per
pixel at the rendered resolution has), opacities U[0.2, 0.9], random colours and d-dim features. Rendered:
RGB + feature + expected depth; the loss summed for backward is a fixed random projection of every output.

Each configuration runs in its own subprocess so that its peak RSS is its own. Prints, asserts nothing.
"""

from __future__ import annotations

import json
import math
import resource
import statistics
import sys
import time


def random_scene(n: int, width: int, height: int, feature_dim: int, seed: int = 0, device: str = "cpu"):
    """(means, quats, scales, opacities, colors, features, viewmat, K) of a random scene in front of the camera."""
    import torch

    g = torch.Generator().manual_seed(seed)
    f = 0.5 * width / math.tan(math.radians(30.0))
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    z = 2.0 + 6.0 * torch.rand(n, generator=g)
    u = torch.rand(n, generator=g) * width
    v = torch.rand(n, generator=g) * height
    means = torch.stack([(u - width / 2) * z / f, (v - height / 2) * z / f, z], dim=-1)
    quats = torch.randn(n, 4, generator=g)
    scales = (z / f)[:, None] * torch.exp(0.3 * torch.randn(n, 3, generator=g))
    opacities = 0.2 + 0.7 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    features = torch.randn(n, feature_dim, generator=g) if feature_dim > 0 else None
    viewmat = torch.eye(4)
    out = [means, quats, scales, opacities, colors, features, viewmat, K]
    return [t.to(device) if t is not None else None for t in out]


def run_one(n: int, width: int, height: int, feature_dim: int, repeats: int, backend: str, threads: int = 0) -> dict:
    """Time one configuration in this process: medians after one warm-up (wall and process CPU time)."""
    import torch

    if threads:
        torch.set_num_threads(threads)

    from ..allocator import tune_allocator
    from ..mapping.render import render

    tune_allocator()

    device = "cuda" if backend == "gsplat" or (backend == "auto" and torch.cuda.is_available()) else "cpu"
    scene = random_scene(n, width, height, feature_dim, device=device)
    params = [t.requires_grad_(True) for t in scene[:6] if t is not None] + [scene[6].requires_grad_(True)]
    g = torch.Generator().manual_seed(1)
    w_rgb = torch.randn(height, width, 3, generator=g).to(device)
    w_f = torch.randn(height, width, max(feature_dim, 1), generator=g).to(device)[..., :feature_dim]
    w_d = torch.randn(height, width, generator=g).to(device)

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    fwd, bwd, fwd_cpu, bwd_cpu = [], [], [], []
    for i in range(repeats + 1):
        for p in params:
            p.grad = None
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        out = render(*scene, width, height, backend=backend)
        loss = (out.color * w_rgb).sum() + (out.depth * w_d).sum()
        if out.feature is not None:
            loss = loss + (out.feature * w_f).sum()
        sync()
        t1, c1 = time.perf_counter(), time.process_time()
        loss.backward()
        sync()
        t2, c2 = time.perf_counter(), time.process_time()
        if i > 0:
            fwd.append((t1 - t0) * 1e3)
            bwd.append((t2 - t1) * 1e3)
            fwd_cpu.append((c1 - c0) * 1e3)
            bwd_cpu.append((c2 - c1) * 1e3)
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "gaussians": n, "width": width, "height": height, "feature_dim": feature_dim, "backend": backend,
        "device": device, "threads": torch.get_num_threads(), "repeats": repeats,
        "forward_ms": round(statistics.median(fwd), 2), "backward_ms": round(statistics.median(bwd), 2),
        "total_ms": round(statistics.median([a + b for a, b in zip(fwd, bwd)]), 2),
        # process CPU time (all threads): less sensitive than wall time to other processes on a shared machine
        "forward_cpu_ms": round(statistics.median(fwd_cpu), 2), "backward_cpu_ms": round(statistics.median(bwd_cpu), 2),
        "visible": int((out.radii > 0).sum()), "peak_rss_mb": round(rss_kb / 1024.0, 1),
    }


if __name__ == "__main__":
    n, w, h, d, reps, backend, threads = json.loads(sys.argv[1])
    print(json.dumps(run_one(n, w, h, d, reps, backend, threads)))
