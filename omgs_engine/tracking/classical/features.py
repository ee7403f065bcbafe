"""Image features: Shi-Tomasi corners, pyramidal KLT with a forward-backward check, ORB for relocalisation."""

from __future__ import annotations

import cv2
import numpy as np


def to_gray(image: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 RGB -> [H, W] uint8."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def detect_corners(gray: np.ndarray, max_corners: int, min_distance: float, existing: np.ndarray | None = None,
                   border: int = 8, quality: float = 0.001) -> np.ndarray:
    """Shi-Tomasi corners [N, 2] float32, at least ``min_distance`` from each other and from ``existing`` [M, 2]."""
    if max_corners <= 0:
        return np.zeros((0, 2), np.float32)
    h, w = gray.shape
    mask = np.zeros((h, w), np.uint8)
    mask[border:h - border, border:w - border] = 255
    if existing is not None and len(existing):
        r = max(1, round(min_distance))
        for x, y in np.round(existing).astype(int):
            cv2.circle(mask, (int(x), int(y)), r, 0, -1)
    pts = cv2.goodFeaturesToTrack(gray, maxCorners=int(max_corners), qualityLevel=quality,
                                  minDistance=float(min_distance), mask=mask, blockSize=5)
    if pts is None:
        return np.zeros((0, 2), np.float32)
    return pts.reshape(-1, 2).astype(np.float32)


class KLTTracker:
    """Pyramidal Lucas-Kanade between consecutive frames; pyramids are built once per frame and reused."""

    def __init__(self, window: int, levels: int, fb_threshold_px: float = 1.0):
        self.window = (int(window), int(window))
        self.levels = int(levels)
        self.fb_threshold = float(fb_threshold_px)
        self.criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)

    def pyramid(self, gray: np.ndarray) -> np.ndarray:
        """What ``track`` takes for a frame (OpenCV 5's Python binding builds the pyramid inside; this is the image)."""
        return gray

    def track(self, pyr0: np.ndarray, pyr1: np.ndarray, pts0: np.ndarray,
              guess: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Track pts0 [N, 2] from pyramid 0 to pyramid 1 -> (pts1 [N, 2], ok [N] bool).

        ``guess`` [N, 2] seeds the search (the motion model's prediction). A point is kept when forward and backward
        tracking agree within ``fb_threshold_px`` and it stays inside the image.
        """
        n = len(pts0)
        if n == 0:
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        p0 = pts0.reshape(-1, 1, 2).astype(np.float32)
        flags = 0
        p1 = None
        if guess is not None:
            p1 = guess.reshape(-1, 1, 2).astype(np.float32).copy()
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st, _ = cv2.calcOpticalFlowPyrLK(pyr0, pyr1, p0, p1, winSize=self.window, maxLevel=self.levels,
                                             criteria=self.criteria, flags=flags)
        p0b, st_b, _ = cv2.calcOpticalFlowPyrLK(pyr1, pyr0, p1, p0.copy(), winSize=self.window,
                                                maxLevel=self.levels, criteria=self.criteria,
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        p1 = p1.reshape(-1, 2)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - pts0.reshape(-1, 2), axis=1)
        h, w = pyr1.shape[:2]
        inside = (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] <= h - 1)
        ok = st.ravel().astype(bool) & st_b.ravel().astype(bool) & (fb < self.fb_threshold) & inside
        return p1, ok


class OrbMatcher:
    """ORB descriptors and ratio-test Hamming matching (relocalisation against keyframes)."""

    def __init__(self, n_features: int = 1000):
        self.orb = cv2.ORB_create(nfeatures=int(n_features), scaleFactor=1.2, nlevels=4, edgeThreshold=15,
                                  patchSize=15, fastThreshold=10)
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING)

    def detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (pixels [N, 2] float32, descriptors [N, 32] uint8)."""
        kps, desc = self.orb.detectAndCompute(gray, None)
        if desc is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
        return np.array([k.pt for k in kps], np.float32), desc

    def match(self, d_query: np.ndarray, d_train: np.ndarray, ratio: float = 0.8,
              max_distance: int = 64) -> np.ndarray:
        """[M, 2] (query index, train index) of matches passing Lowe's ratio test and a distance bound."""
        if len(d_query) < 2 or len(d_train) < 2:
            return np.zeros((0, 2), int)
        out = []
        for pair in self.bf.knnMatch(d_query, d_train, k=2):
            if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance and pair[0].distance <= max_distance:
                out.append((pair[0].queryIdx, pair[0].trainIdx))
        return np.array(out, int).reshape(-1, 2)


__all__ = ["KLTTracker", "OrbMatcher", "detect_corners", "to_gray"]
