import numpy as np

from omgs_engine.camera import Intrinsics
from omgs_engine.mapping.depth_fill import fill_pointmap, push_pull_fill


def test_push_pull_recovers_a_plane_from_sparse_samples(rng):
    h, w = 48, 64
    v, u = np.mgrid[0:h, 0:w]
    depth = 1.0 + 0.01 * u + 0.005 * v
    weight = (rng.random((h, w)) < 0.1).astype(float)
    filled = push_pull_fill(np.where(weight > 0, depth, 0), weight)
    np.testing.assert_allclose(filled[weight > 0], depth[weight > 0], rtol=1e-6)  # kept samples unchanged
    assert np.median(np.abs(filled - depth) / depth) < 0.02


def test_fill_pointmap_puts_new_points_on_their_rays():
    K = Intrinsics(50.0, 50.0, 15.5, 11.5, 32, 24)
    v, u = np.mgrid[0:24, 0:32]
    z = np.full((24, 32), 2.0)
    pts = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], -1).astype(np.float32)
    conf = np.zeros((24, 32), np.float32)
    conf[::4, ::4] = 1.0
    out_p, out_c = fill_pointmap(np.where(conf[..., None] > 0, pts, 0), conf, K, fill_confidence=0.05)
    hole = conf == 0
    assert np.all(out_c[hole] == 0.05) and np.all(out_c[~hole] == 1.0)
    np.testing.assert_allclose(out_p[hole], pts[hole], rtol=1e-4)


def test_too_few_points_left_alone():
    K = Intrinsics(50.0, 50.0, 15.5, 11.5, 32, 24)
    pts = np.zeros((24, 32, 3), np.float32)
    conf = np.zeros((24, 32), np.float32)
    p2, c2 = fill_pointmap(pts, conf, K)
    assert (c2 == 0).all()
