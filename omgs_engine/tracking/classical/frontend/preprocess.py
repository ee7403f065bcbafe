"""Each frame's image before tracking: the size check, undistortion when the camera carries distortion, and the
rolling-shutter correction from the angular velocity of the previous frames."""

from __future__ import annotations

import numpy as np

from ....camera import Undistorter
from ....frame import Frame
from ....lie import hat, so3_log
from .tracks import track_rotation


class ImageInput:
    """Mixin of :class:`ClassicalFrontend`: the image a frame is tracked on."""

    def _prepare(self, frame: Frame) -> np.ndarray:
        """The frame's image, undistorted when its intrinsics carry distortion (datasets may have done it already)."""
        w, h = self.intrinsics.width, self.intrinsics.height
        if frame.image.shape[:2] != (h, w):
            raise ValueError(f"frame {frame.index} is {frame.image.shape[1]}x{frame.image.shape[0]} but the frontend "
                             f"was built for {w}x{h}")
        image = frame.image
        if frame.intrinsics.has_distortion:
            if self.undistorter is None or self.undistorter.source != frame.intrinsics:
                self.undistorter = Undistorter(frame.intrinsics)
            image = self.undistorter(image)
        if self.cfg.rolling_shutter_readout_s > 0:
            image = self._rolling_shutter_correct(image)
        return image

    def _angular_velocity(self) -> np.ndarray | None:
        """Body-frame angular velocity [3] rad/s between the two previous frames from their shared tracks (trimmed
        Kabsch on the rays: the rotation-only model), or None before there are two frames."""
        if self.prev2_ids is None or self.prev_ids is None or self.prev_ts is None or self.prev2_ts is None:
            return None
        dt = self.prev_ts - self.prev2_ts
        if dt <= 0:
            return None
        R = track_rotation(self.prev2_ids, self.prev2_uv, self.prev_ids, self.prev_uv, self.K)
        if R is None:
            return None
        # R maps rays of the older camera to the newer one (R_cw(new) R_wc(old)); the body rotation is its inverse
        return -so3_log(R) / dt

    def _rolling_shutter_correct(self, image: np.ndarray) -> np.ndarray:
        """Resample a rolling-shutter image as if every row were exposed at the middle row's time: row v is read
        ``(v - h/2) / h * rolling_shutter_readout_s`` after it, and the camera turns meanwhile at the angular velocity
        of the previous frames (constant-velocity model; the rotation homography K R(v) K^-1 per row, translation
        during the read-out neglected). The corrected image is what every later step (and the keyframe image) uses."""
        import cv2

        omega = self._angular_velocity()
        if omega is None or not np.all(np.isfinite(omega)):
            return image
        h, w = image.shape[:2]
        th = np.linalg.norm(omega)
        if th < 1e-9:
            return image
        rows = np.arange(h, dtype=np.float64)
        ang = -(rows - h / 2) / h * self.cfg.rolling_shutter_readout_s * th  # [h] rotation back to the middle row
        Wn = hat(omega / th)
        R = np.eye(3) + np.sin(ang)[:, None, None] * Wn + (1 - np.cos(ang))[:, None, None] * (Wn @ Wn)  # [h, 3, 3]
        H = self.K @ R @ np.linalg.inv(self.K)  # [h, 3, 3]: corrected pixel of row v -> pixel in the captured image
        u = np.arange(w, dtype=np.float64)[None, :]
        p = [H[:, i, 0:1] * u + (H[:, i, 1] * rows + H[:, i, 2])[:, None] for i in range(3)]
        mx, my = (p[0] / p[2]).astype(np.float32), (p[1] / p[2]).astype(np.float32)
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


__all__ = ["ImageInput"]
