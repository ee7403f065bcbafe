"""Corners and KLT on images moved by a known shift."""

from __future__ import annotations

import cv2
import numpy as np

from omgs_engine.tracking.classical.features import KLTTracker, OrbMatcher, detect_corners


def _image(rng, h=120, w=160):
    t = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.5)
    return cv2.normalize(t, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def test_corners_keep_their_distance(rng):
    img = _image(rng)
    pts = detect_corners(img, 100, 10.0)
    assert 20 <= len(pts) <= 100
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
    assert d.min() >= 10.0 - 1e-3
    few = detect_corners(img, 15, 10.0)
    more = detect_corners(img, 50, 10.0, existing=few)
    assert len(more) > 10
    assert np.linalg.norm(more[:, None] - few[None], axis=2).min() >= 9.0


def test_klt_follows_known_shift_and_rejects_lost_points(rng):
    img = _image(rng)
    M = np.float32([[1, 0, 3.5], [0, 1, -2.0]])
    moved = cv2.warpAffine(img, M, (160, 120), borderMode=cv2.BORDER_REFLECT)
    pts = detect_corners(img, 80, 8.0, border=12)
    klt = KLTTracker(15, 2)
    p1, ok = klt.track(img, moved, pts)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(np.median(p1[ok] - pts[ok], axis=0), [3.5, -2.0], atol=0.05)
    noise = rng.uniform(0, 255, img.shape).astype(np.uint8)  # an unrelated frame
    _, ok2 = klt.track(img, noise, pts)
    assert ok2.mean() < 0.3


def test_orb_matches_itself(rng):
    img = _image(rng, 240, 320)
    orb = OrbMatcher(300)
    uv, d = orb.detect(img)
    assert len(uv) > 50 and d.shape == (len(uv), 32)
    m = orb.match(d, d)
    assert len(m) == 0 or (m[:, 0] == m[:, 1]).mean() > 0.99
    shifted = cv2.warpAffine(img, np.float32([[1, 0, 5], [0, 1, 3]]), (320, 240))
    uv2, d2 = orb.detect(shifted)
    m = orb.match(d2, d)
    assert len(m) > 30
    np.testing.assert_allclose(np.median(uv2[m[:, 0]] - uv[m[:, 1]], axis=0), [5, 3], atol=0.6)
