"""3D Gaussian splatting PLY in the INRIA layout, plus the semantic feature as ``f_sem_0 .. f_sem_{d-1}``.

Per vertex: x y z, nx ny nz (zeros), f_dc_0..2 (colour as SH degree-0 coefficients, (c - 0.5) / C0 with
C0 = 0.28209479), opacity (logit), scale_0..2 (log), rot_0..3 (wxyz quaternion), f_sem_*. Viewers of the INRIA format
(SIBR, SuperSplat, gsplat's tools) read the file and ignore the extra properties.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..mapping.gaussians import GaussianMap

SH_C0 = 0.28209479177387814


def _fields(d: int) -> list[str]:
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"] + [f"f_sem_{i}" for i in range(d)])


def write_ply(gmap: GaussianMap, path: str | Path) -> Path:
    """Write the map as a binary little-endian PLY; returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as fh:
        _write_to(gmap, fh)
    return p


def ply_bytes(gmap: GaussianMap) -> bytes:
    """The PLY file as bytes (for HTTP responses)."""
    import io

    buf = io.BytesIO()
    _write_to(gmap, buf)
    return buf.getvalue()


def _write_to(gmap: GaussianMap, fh) -> None:
    from plyfile import PlyData, PlyElement

    t = gmap.tensors()
    n, d = len(gmap), gmap.feature_dim
    cols = [t["means"], torch.zeros(n, 3), (t["colors"] - 0.5) / SH_C0, t["logit_opacities"][:, None],
            t["log_scales"], t["quats"], t["features"]]
    widths = [3, 3, 3, 1, 3, 4, d]  # explicit: an empty map (nothing tracked yet) is a valid PLY of 0 vertices
    data = torch.cat([c.float().reshape(n, w) for c, w in zip(cols, widths, strict=True)], dim=1).numpy()
    names = _fields(d)
    arr = np.empty(n, dtype=[(name, "f4") for name in names])
    for i, name in enumerate(names):
        arr[name] = data[:, i]
    PlyData([PlyElement.describe(arr, "vertex")], text=False).write(fh)


def read_ply(path: str | Path, device: str | torch.device = "cpu") -> GaussianMap:
    """Read an INRIA-layout PLY (with or without ``f_sem_*``; higher SH bands are ignored) into a GaussianMap."""
    from plyfile import PlyData

    ply = PlyData.read(str(path))
    if "vertex" not in ply:
        raise ValueError(f"{path}: no vertex element")
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
            "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [k for k in need if k not in names]
    if missing:
        raise ValueError(f"{path}: not a 3DGS PLY, missing {missing}")
    sem = sorted((k for k in names if k.startswith("f_sem_")), key=lambda k: int(k[6:]))
    col = lambda keys: torch.as_tensor(np.stack([np.asarray(v[k], dtype=np.float32) for k in keys], 1))  # noqa: E731
    n = len(v.data)
    tensors = {
        "means": col(["x", "y", "z"]),
        "colors": col(["f_dc_0", "f_dc_1", "f_dc_2"]) * SH_C0 + 0.5,
        "logit_opacities": col(["opacity"])[:, 0],
        "log_scales": col(["scale_0", "scale_1", "scale_2"]),
        "quats": col(["rot_0", "rot_1", "rot_2", "rot_3"]),
        "features": col(sem) if sem else torch.zeros(n, 0),
        "keyframe_ids": torch.full((n,), -1, dtype=torch.long),
    }
    gmap = GaussianMap(len(sem), device)
    gmap.load_tensors(tensors)
    return gmap
