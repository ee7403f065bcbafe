import io

import numpy as np
import pytest
import torch
from plyfile import PlyData

from omgs_engine.camera import Intrinsics
from omgs_engine.export.ply import SH_C0, ply_bytes, read_ply, write_ply
from omgs_engine.mapping.gaussians import GaussianMap


def small_map(d=3):
    g = GaussianMap(feature_dim=d)
    pts = np.array([[0.0, 0.0, 2.0], [0.2, 0.1, 2.5], [-0.3, 0.2, 3.0]])
    g.add_from_pointmap(pts, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.2, 0.4, 0.6]]), np.ones(3), 7,
                        cam_center=np.zeros(3), focal=100.0, voxel_size=0.01)
    with torch.no_grad():
        g.features.copy_(torch.arange(3 * d, dtype=torch.float32).reshape(3, d))
        g.quats.copy_(torch.tensor([[0.9, 0.1, 0.2, 0.3], [1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]]))
    return g


def test_inria_layout_and_values(tmp_path):
    g = small_map()
    p = write_ply(g, tmp_path / "m.ply")
    v = PlyData.read(str(p))["vertex"]
    names = [q.name for q in v.properties]
    assert names[:17] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0",
                          "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert names[17:] == ["f_sem_0", "f_sem_1", "f_sem_2"]
    assert np.allclose(v["f_dc_0"], (np.array([1.0, 0.0, 0.2]) - 0.5) / SH_C0, atol=1e-6)
    assert np.allclose(v["opacity"], 0.0, atol=1e-6)  # logit(0.5)
    assert np.allclose(v["scale_0"], np.log(np.array([2.0, np.sqrt(0.05 + 6.25), np.sqrt(0.13 + 9)]) / 100), atol=1e-5)
    assert np.allclose(v["rot_0"], [0.9, 1, 0.5]) and np.allclose(v["f_sem_2"], [2, 5, 8])


def test_round_trip_renders_identically(tmp_path):
    g = small_map()
    p = write_ply(g, tmp_path / "m.ply")
    h = read_ply(p)
    assert len(h) == 3 and h.feature_dim == 3
    for k in ("means", "quats", "log_scales", "logit_opacities", "colors", "features"):
        assert torch.allclose(getattr(g, k), getattr(h, k), atol=1e-6), k
    intr = Intrinsics(100.0, 100.0, 15.5, 11.5, 32, 24)
    a, b = g.render(np.eye(4), intr), h.render(np.eye(4), intr)
    assert torch.allclose(a.color, b.color, atol=1e-6) and torch.allclose(a.feature, b.feature, atol=1e-5)
    assert ply_bytes(g) == p.read_bytes()


def test_reads_plain_inria_file_without_semantics(tmp_path):
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "f_rest_0", "opacity", "scale_0",
             "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    arr = np.zeros(2, dtype=[(n, "f4") for n in names])
    arr["rot_0"] = 1.0
    arr["z"] = [1.0, 2.0]
    from plyfile import PlyElement

    PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp_path / "plain.ply"))
    g = read_ply(tmp_path / "plain.ply")
    assert len(g) == 2 and g.feature_dim == 0
    assert torch.allclose(g.colors, torch.full((2, 3), 0.5))


def test_rejects_non_gaussian_ply(tmp_path):
    from plyfile import PlyElement

    arr = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp_path / "pts.ply"))
    with pytest.raises(ValueError, match="not a 3DGS PLY"):
        read_ply(tmp_path / "pts.ply")


def test_empty_map_is_a_valid_ply(tmp_path):
    """Before the first keyframe (a monocular start without parallax yet) the map is empty: 0 vertices, same layout."""
    g = GaussianMap(feature_dim=4)
    p = write_ply(g, tmp_path / "empty.ply")
    v = PlyData.read(str(p))["vertex"]
    assert len(v.data) == 0 and [q.name for q in v.properties][-4:] == [f"f_sem_{i}" for i in range(4)]
    assert PlyData.read(io.BytesIO(ply_bytes(g)))["vertex"].count == 0
    back = read_ply(p)
    assert len(back) == 0 and back.feature_dim == 4
