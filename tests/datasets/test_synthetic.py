"""Synthetic scenes: determinism, ground-truth self-consistency, camera motion, texture signal, TUM round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from omgs_engine.datasets import open_dataset
from omgs_engine.datasets.synthetic import CLASS_NAMES, render_sequence, write_tum
from omgs_engine.lie import inv_pose, so3_log


@pytest.fixture(scope="module")
def seq():
    return render_sequence(1, frames=30, width=160, height=120, n_objects=6)


def _reproject(src, dst, T_src, T_dst):
    """Warp dst's colours into src's pixels through src's depth; returns (src colours, warped colours) on co-visible."""
    import cv2

    k = src.intrinsics
    h, w = src.depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = src.depth.astype(np.float64)
    pts = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z, np.ones_like(z)], axis=-1).reshape(-1, 4)
    pj = (inv_pose(T_dst) @ T_src @ pts.T).T
    uj = k.fx * pj[:, 0] / pj[:, 2] + k.cx
    vj = k.fy * pj[:, 1] / pj[:, 2] + k.cy
    inside = (pj[:, 2] > 0.05) & (uj >= 0) & (uj <= w - 1) & (vj >= 0) & (vj <= h - 1)
    ui, vi = np.clip(np.round(uj).astype(int), 0, w - 1), np.clip(np.round(vj).astype(int), 0, h - 1)
    visible = inside & (np.abs(dst.depth[vi, ui] - pj[:, 2]) < 0.01 * pj[:, 2])
    mapx = uj.reshape(h, w).astype(np.float32)
    mapy = vj.reshape(h, w).astype(np.float32)
    warped = cv2.remap(dst.image.astype(np.float32) / 255, mapx, mapy, cv2.INTER_LINEAR).reshape(-1, 3)
    return src.image.reshape(-1, 3)[visible] / 255.0, warped[visible], visible


def test_deterministic_by_seed():
    a = render_sequence(4, frames=3, width=64, height=48, n_objects=3)
    b = render_sequence(4, frames=3, width=64, height=48, n_objects=3)
    c = render_sequence(5, frames=3, width=64, height=48, n_objects=3)
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(fa.image, fb.image)
        np.testing.assert_array_equal(fa.depth, fb.depth)
        np.testing.assert_array_equal(fa.gt_T_wc, fb.gt_T_wc)
    assert not np.array_equal(a[0].image, c[0].image)


def test_frames_carry_full_ground_truth(seq):
    assert seq.class_names == CLASS_NAMES and seq.has_depth and seq.has_gt
    for f in (seq[0], seq[-1]):
        assert f.image.dtype == np.uint8 and f.image.shape == (120, 160, 3)
        assert f.depth.dtype == np.float32 and f.depth.min() > 0.1
        assert f.labels.dtype == np.int32 and f.labels.min() >= 0 and f.labels.max() < len(CLASS_NAMES)
        # every instance has exactly one class
        for iid in np.unique(f.instances):
            assert len(np.unique(f.labels[f.instances == iid])) == 1
        # objects (instances >= 6) are in view
        assert (f.instances >= 6).mean() > 0.1
    objects = {CLASS_NAMES[o.class_id] for o in seq.scene.objects}
    assert len(objects) == 6 and {"floor", "wall"} <= {CLASS_NAMES[c] for c in np.unique(seq[0].labels)}


def test_gt_is_photometrically_self_consistent(seq):
    i, j = 0, 8
    a, b, visible = _reproject(seq[i], seq[j], seq.poses[i], seq.poses[j])
    assert visible.mean() > 0.5
    err = np.abs(a - b)
    assert np.median(err) < 0.03, np.median(err)
    # control: with a wrong pose for the target the agreement is lost
    wrong = seq.poses[j].copy()
    wrong[:3, 3] += np.array([0.15, 0.0, 0.0])
    a2, b2, _ = _reproject(seq[i], seq[j], seq.poses[i], wrong)
    assert np.median(np.abs(a2 - b2)) > 3 * np.median(err)


def test_camera_moves_like_a_hand_held_camera():
    s = render_sequence(2, frames=60, width=32, height=24)
    p = s.poses[:, :3, 3]
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert 0.3 < steps.sum() < 2.0  # tens of centimetres over two seconds
    assert steps.max() < 0.05  # smooth: no jumps
    angle = np.degrees(np.linalg.norm(so3_log(s.poses[0, :3, :3].T @ s.poses[-1, :3, :3])))
    assert angle > 5.0
    for T in s.poses:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


def test_texture_has_trackable_corners(seq):
    import cv2

    gray = cv2.cvtColor(seq[0].image, cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(gray, 500, 0.01, 4)
    assert corners is not None and len(corners) > 100


def test_write_tum_round_trip(tmp_path, seq):
    sub = render_sequence(3, frames=4, width=64, height=48, n_objects=4)
    write_tum(sub, tmp_path / "scene")
    assert (tmp_path / "scene" / "groundtruth.txt").is_file()
    back = open_dataset(f"tum:{tmp_path / 'scene'}")
    assert len(back) == 4 and back.class_names == CLASS_NAMES and back.has_depth and back.has_gt
    assert back.intrinsics == sub.intrinsics
    for fa, fb in zip(sub, back):
        assert abs(fa.timestamp - fb.timestamp) < 1e-6
        np.testing.assert_array_equal(fa.image, fb.image)
        np.testing.assert_allclose(fa.depth, fb.depth, atol=1.0 / 5000)
        np.testing.assert_array_equal(fa.labels, fb.labels)
        np.testing.assert_array_equal(fa.instances, fb.instances)
        np.testing.assert_allclose(fa.gt_T_wc, fb.gt_T_wc, atol=1e-6)


def test_open_dataset_synthetic_options():
    d = open_dataset("synthetic:3?frames=12&size=48x32&objects=2", max_frames=3, stride=2)
    assert len(d) == 3 and d.intrinsics.width == 48 and d.intrinsics.height == 32
    assert [f.index for f in d] == [0, 1, 2]
    np.testing.assert_allclose(d.timestamps(), [0, 2 / 30, 4 / 30])
    assert len(d.scene.objects) == 2
    stacked = open_dataset("synthetic:2?frames=2&size=48x32&stacked=2")  # as omgs synth --stacked 2
    assert sum(o.on >= 0 for o in stacked.scene.objects) == 2
    with pytest.raises(ValueError, match="max_frames must be >= 1"):
        open_dataset("synthetic:0", max_frames=-2)
    with pytest.raises(ValueError, match="unknown synthetic option"):
        open_dataset("synthetic:1?colour=red")
    with pytest.raises(ValueError, match="integer seed"):
        open_dataset("synthetic:abc")


def test_cmd_synth(tmp_path):
    from omgs_engine.cli import main

    assert main(["synth", "--seed", "0", "--frames", "3", "--size", "40x30", "--objects", "2",
                 "--out", str(tmp_path / "s")]) == 0
    assert len(list((tmp_path / "s" / "rgb").glob("*.png"))) == 3
    assert len(list((tmp_path / "s" / "labels").glob("*.png"))) == 3
    # seed 2 has a sofa and a table: two small objects stand on them, and classes.json says on what
    assert main(["synth", "--seed", "2", "--frames", "1", "--size", "40x30", "--stacked", "2",
                 "--out", str(tmp_path / "t")]) == 0
    meta = json.loads((tmp_path / "t" / "classes.json").read_text())
    on = {i["id"]: i["on"] for i in meta["instances"] if "on" in i}
    assert len(on) == 2 and all(6 <= s < 12 for s in on.values())


def test_supersampling_keeps_exact_geometry():
    plain = render_sequence(2, frames=2, width=48, height=36, n_objects=3)
    aa = open_dataset("synthetic:2?frames=2&size=48x36&objects=3&aa=3")
    for a, b in zip(plain, aa):
        np.testing.assert_allclose(a.depth, b.depth, rtol=1e-6)  # middle ray = pixel centre
        np.testing.assert_array_equal(a.labels, b.labels)
        diff = np.abs(a.image.astype(int) - b.image.astype(int))
        assert 0 < diff.mean() < 20  # smoother, same picture
    with pytest.raises(ValueError, match="odd"):
        render_sequence(0, frames=1, width=16, height=16, supersample=2)


def test_depth_back_projects_onto_the_analytic_surfaces(seq):
    """Known answer: back-projected floor pixels lie at z = 0, ceiling at the room height, walls on their planes,
    spheres on their surface."""
    f, T, k = seq[5], seq.poses[5], seq.intrinsics
    h, w = f.depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = f.depth.astype(np.float64)
    pc = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], -1).reshape(-1, 3)
    pw = pc @ T[:3, :3].T + T[:3, 3]
    inst = f.instances.ravel()
    sc = seq.scene
    tol = 1e-4 * z.max()  # float32 depth
    assert np.abs(pw[inst == 0, 2]).max() < tol
    if (inst == 1).any():
        assert np.abs(pw[inst == 1, 2] - sc.room_height).max() < tol
    for wall, (axis, sign) in {2: (0, -1), 3: (0, 1), 4: (1, -1), 5: (1, 1)}.items():
        if (inst == wall).any():
            assert np.abs(pw[inst == wall, axis] - sign * sc.room_half[axis]).max() < tol
    for obj in sc.objects:
        m = inst == obj.instance_id
        if not m.any():
            continue
        rel = pw[m] - obj.center
        if obj.shape == "sphere":
            assert np.abs(np.linalg.norm(rel, axis=1) - obj.half[0]).max() < tol
        elif obj.shape == "box":  # on a face: the largest normalised local coordinate is 1
            c, s_ = np.cos(obj.yaw), np.sin(obj.yaw)
            local = rel @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
            assert np.abs(np.abs(local / obj.half).max(axis=1) - 1).max() < tol / obj.half.min()
        else:  # on the side (radius r) or a cap (|z| = half height)
            side = np.abs(np.hypot(rel[:, 0], rel[:, 1]) - obj.half[0])
            cap = np.abs(np.abs(rel[:, 2]) - obj.half[2])
            assert np.minimum(side, cap).max() < tol


def test_lazy_rendering_gives_the_same_frames(monkeypatch):
    from omgs_engine.datasets.synthetic import SyntheticSequence

    eager = render_sequence(6, frames=5, width=40, height=30, n_objects=2)
    monkeypatch.setattr(SyntheticSequence, "EAGER_PIXELS", 0)
    monkeypatch.setattr(SyntheticSequence, "CACHE_FRAMES", 2)
    lazy = render_sequence(6, frames=5, width=40, height=30, n_objects=2)
    assert eager.eager and not lazy.eager and len(lazy._views) == 0
    for i in (4, 0, 2, 4):
        np.testing.assert_array_equal(lazy[i].image, eager[i].image)
        np.testing.assert_array_equal(lazy[i].labels, eager[i].labels)
    assert len(lazy._views) == 2


def test_klt_flow_agrees_with_ground_truth_motion(seq):
    """The texture carries trackable signal: pyramidal KLT between consecutive frames follows the GT flow."""
    import cv2

    a, b = seq[10], seq[11]
    g0 = cv2.cvtColor(a.image, cv2.COLOR_RGB2GRAY)
    g1 = cv2.cvtColor(b.image, cv2.COLOR_RGB2GRAY)
    pts = cv2.goodFeaturesToTrack(g0, 300, 0.01, 5).reshape(-1, 2)
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, pts.astype(np.float32), None, winSize=(15, 15), maxLevel=2)
    k = seq.intrinsics
    ui, vi = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
    z = a.depth[vi, ui].astype(np.float64)
    pc = np.stack([(pts[:, 0] - k.cx) / k.fx * z, (pts[:, 1] - k.cy) / k.fy * z, z, np.ones_like(z)], axis=1)
    pj = (inv_pose(seq.poses[11]) @ seq.poses[10] @ pc.T).T
    gt = np.stack([k.fx * pj[:, 0] / pj[:, 2] + k.cx, k.fy * pj[:, 1] / pj[:, 2] + k.cy], axis=1)
    ok = st.ravel() == 1
    assert ok.mean() > 0.8
    err = np.linalg.norm(nxt[ok] - gt[ok], axis=1)
    assert np.median(err) < 0.5, np.median(err)  # measured ~0.1 px at 160x120
    assert np.median(np.linalg.norm(gt - pts, axis=1)) > 0.3  # the camera really moves between frames


def test_stacked_objects_stand_on_their_supports():
    from omgs_engine.datasets.synthetic.scene import _SHAPE_OF, make_scene

    for seed in range(6):
        flat, stacked = make_scene(seed), make_scene(seed, n_stacked=2)
        n = len(flat.objects)
        for a, b in zip(flat.objects, stacked.objects[:n]):  # the floor objects do not depend on n_stacked
            assert a.class_id == b.class_id and np.array_equal(a.center, b.center) and b.on == -1
        extra = stacked.objects[n:]
        assert 1 <= len(extra) <= 2 and len({o.on for o in extra}) == len(extra)  # at most one per support
        by_id = {o.instance_id: o for o in stacked.objects}
        for o in extra:
            sup = by_id[o.on]
            assert CLASS_NAMES[sup.class_id] in ("table", "cabinet", "sofa", "stool")
            # the shape of its class (a stacked lamp or bin is a cylinder, as on the floor), with a real size
            assert o.shape == _SHAPE_OF[CLASS_NAMES[o.class_id]] and np.all(o.half > 0)
            if o.shape != "box":
                assert o.half[0] == o.half[1]
            assert np.isclose(o.center[2] - o.half[2], sup.center[2] + sup.half[2])  # resting on its top
            c = np.cos(sup.yaw), np.sin(sup.yaw)
            d = o.center[:2] - sup.center[:2]
            local = np.array([c[0] * d[0] + c[1] * d[1], -c[1] * d[0] + c[0] * d[1]])
            if sup.shape == "box":
                assert np.all(np.abs(local) <= sup.half[:2] + 1e-9)
            else:
                assert np.hypot(*local) <= sup.half[0]
        np.testing.assert_array_equal(  # nor does the camera path
            render_sequence(seed, frames=2, width=32, height=24).poses,
            render_sequence(seed, frames=2, width=32, height=24, n_stacked=2).poses)
    seq = render_sequence(11, frames=12, width=128, height=96, n_stacked=2)
    ids = np.unique(np.concatenate([seq.view(i).instances.ravel() for i in range(12)]))
    assert {o.instance_id for o in seq.scene.objects if o.on >= 0} <= set(ids.tolist())  # they are seen
    with pytest.raises(ValueError):
        make_scene(0, n_stacked=-1)


def test_part_ids_split_objects_into_their_faces(seq):
    """parts // 8 is the instance; every box face is one plane of its box; a cylinder's caps are level."""
    k = seq.intrinsics
    boxes = {o.instance_id: o for o in seq.scene.objects if o.shape == "box"}
    faces_seen = 0
    for r in (0, 15, 29):
        v = seq.view(r)
        np.testing.assert_array_equal(v.parts // 8, v.instances)
        u, w = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
        cam = np.stack([(u - k.cx) / k.fx * v.depth, (w - k.cy) / k.fy * v.depth, v.depth], -1)
        T = seq.poses[r]
        world = cam @ T[:3, :3].T + T[:3, 3]
        for pid in np.unique(v.parts):
            iid, face = divmod(int(pid), 8)
            m = v.parts == pid
            if iid not in boxes or m.sum() < 20:
                continue
            obj = boxes[iid]
            local = (world[m] - obj.center) @ np.array([[np.cos(obj.yaw), -np.sin(obj.yaw), 0],
                                                         [np.sin(obj.yaw), np.cos(obj.yaw), 0], [0, 0, 1]])
            axis, positive = divmod(face, 2)
            target = obj.half[axis] if positive else -obj.half[axis]
            assert np.allclose(local[:, axis], target, atol=1e-3)  # the face of its id
            faces_seen += 1
    assert faces_seen >= 6


def test_revisit_path_walks_the_arc_out_and_back():
    arc = render_sequence(2, frames=200, width=32, height=24)
    back = open_dataset("synthetic:2?frames=200&size=32x24&path=revisit")
    p, q = arc.poses[:, :3, 3], back.poses[:, :3, 3]
    np.testing.assert_allclose(q[:100], p[:100], atol=0.25)  # the first half is the arc (same seed, same wobble)
    # the second half comes back: frame 199 - k is near frame k, far from where the arc went on to
    near = np.linalg.norm(q[199 - np.arange(0, 100)] - q[np.arange(0, 100)], axis=1)
    assert near.max() < 0.5 and np.linalg.norm(q[-1] - q[0]) < np.linalg.norm(p[-1] - p[0]) * 0.4
    steps = np.linalg.norm(np.diff(q, axis=0), axis=1)
    assert steps.max() < 0.05  # the turn is smooth too
    with pytest.raises(ValueError, match="unknown camera path"):
        open_dataset("synthetic:2?frames=4&size=32x24&path=zigzag")
