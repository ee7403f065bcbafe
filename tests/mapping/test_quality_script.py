import numpy as np

from omgs_engine.bench.mapping import depth_to_points, fill_depth_holes, keyframe_from_frame
from omgs_engine.camera import Intrinsics
from omgs_engine.frame import Frame


def test_depth_to_points_back_projects_pixel_centres():
    intr = Intrinsics(10.0, 20.0, 1.0, 2.0, 4, 5)
    d = np.full((5, 4), 2.0, np.float32)
    p = depth_to_points(d, intr)
    assert np.allclose(p[2, 1], [0.0, 0.0, 2.0]) and np.allclose(p[4, 3], [(3 - 1) / 10 * 2, (4 - 2) / 20 * 2, 2])


def test_fill_depth_holes_takes_the_nearest_valid_depth():
    d = np.array([[1.0, 0.0, 0.0, 4.0]], np.float32)
    filled, mask = fill_depth_holes(d)
    assert np.allclose(filled, [[1, 1, 4, 4]]) and mask.tolist() == [[False, True, True, False]]
    empty, m2 = fill_depth_holes(np.zeros((2, 2), np.float32))
    assert not m2.any() and not empty.any()


def test_keyframe_from_frame_marks_filled_pixels_with_lower_confidence():
    intr = Intrinsics(10.0, 10.0, 1.5, 1.0, 4, 3)
    depth = np.ones((3, 4), np.float32)
    depth[1, 2] = 0
    f = Frame(0, 0.0, np.zeros((3, 4, 3), np.uint8), intr, gt_T_wc=np.eye(4), depth=depth)
    kf = keyframe_from_frame(3, f, fill_holes=True)
    assert kf.id == 3 and kf.confidence[1, 2] == 0.5 and kf.confidence[0, 0] == 1.0 and kf.points[1, 2, 2] == 1.0
    assert keyframe_from_frame(3, f).confidence[1, 2] == 0.0


def test_run_reports_train_and_held_out_psnr_and_saves_error_images(tmp_path):
    from omgs_engine.bench.mapping import run
    from omgs_engine.config import MappingConfig

    cfg = MappingConfig(map_resolution=48, iterations_per_keyframe=2, final_iterations=2, renderer="torch")
    out = run("synthetic:0", (48, 36), 4, 3, 0, cfg, threads=1, save_dir=str(tmp_path))
    assert out["keyframes"] == 2 and out["held_out"] == 2 and [v["frame"] for v in out["per_view"]] == [1, 2]
    # GT depth and poses: the initial map already renders the views; floors from what this fixed run reaches
    # (2026-12-19: held-out 19.87 dB, training views 20.73 dB, the same with 1 or 2 threads)
    assert out["psnr"] >= 18.5 and out["psnr_train"] >= 19.5
    # and the optimisation improves on the initial map (0 iterations: training views 19.59 dB)
    untrained = run("synthetic:0", (48, 36), 4, 3, 0, MappingConfig(map_resolution=48, iterations_per_keyframe=0,
                                                                     final_iterations=0, renderer="torch"), threads=1)
    assert out["psnr_train"] > untrained["psnr_train"] + 0.5 and out["ssim"] > untrained["ssim"]
    names = {p.name for p in tmp_path.iterdir()}
    assert {"0001_render.png", "0001_gt.png", "0001_err.png", "train_0000_err.png", "train_0003_render.png"} <= names
