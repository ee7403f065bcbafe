"""Frame sources (OpenCV): a video file or a folder of images, with frame-rate subsampling, resizing and intrinsics.

    src = open_source("walk.mp4", fps=10, resize=320, intrinsics="cam.yaml")
    print(src.intrinsics.describe())          # says "guessed from ..." when no calibration was given
    for f in src:                             # SourceFrame(index, source_index, timestamp, image [H, W, 3] RGB uint8)
        ...

Device poses (a phone's ARKit / ARCore track, a headset's) go with the frames from a file beside them
(:func:`read_device_poses`: a TUM trajectory or a JSON list), matched by timestamp, or by frame number in JSON::

    src = open_source("frames/", device_poses="frames/poses.json")   # SourceFrame.device is a DeviceSample or None

``index`` counts the frames a source emits (0, 1, 2 ... after subsampling); it is the stream's ``seq``, so the same
source opened with the same options always maps a seq to the same image, which is what resuming an upload relies on.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import DEFAULT_HFOV_DEG, CameraIntrinsics

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DEFAULT_FOLDER_FPS = 30.0

Resize = int | tuple[int, int] | None


@dataclass(frozen=True)
class DeviceSample:
    """A device's own pose of one frame: ``T_wc`` 16 floats row-major camera-to-world (metres, gravity-aligned, OpenCV
    camera axes), with the optional gravity vector, confidence in [0, 1] and tracking state (normal / limited /
    not_available), as :class:`~omgs_client.protocol.FrameMessage` carries them."""

    T_wc: tuple[float, ...]
    gravity: tuple[float, float, float] | None = None
    confidence: float | None = None
    tracking_state: str | None = None

    def message_fields(self) -> dict:
        """The ``FrameMessage`` fields of this sample."""
        return {"device_pose": [float(v) for v in self.T_wc],
                "gravity": None if self.gravity is None else [float(v) for v in self.gravity],
                "device_confidence": self.confidence, "device_tracking_state": self.tracking_state}


@dataclass(frozen=True)
class SourceFrame:
    index: int  # position in the emitted sequence (the stream seq)
    source_index: int  # frame number in the video / position in the folder listing
    timestamp: float  # seconds
    image: np.ndarray  # [H, W, 3] uint8 RGB
    device: DeviceSample | None = None  # the device's pose of this frame, when a device-pose file was given


class DevicePoses:
    """Device poses read from a file, looked up per frame: by frame number (``frame`` keys in JSON) or by the
    nearest timestamp within ``max_dt`` seconds."""

    def __init__(self, by_index: dict[int, DeviceSample], stamps: np.ndarray, samples: list[DeviceSample],
                 path: Path, max_dt: float = 0.02):
        self.by_index, self.stamps, self.samples, self.path, self.max_dt = by_index, stamps, samples, path, max_dt

    def __len__(self) -> int:
        return len(self.by_index) + len(self.samples)

    def lookup(self, source_index: int, timestamp: float) -> DeviceSample | None:
        if source_index in self.by_index:
            return self.by_index[source_index]
        if not len(self.stamps):
            return None
        j = int(np.argmin(np.abs(self.stamps - timestamp)))
        return self.samples[j] if abs(self.stamps[j] - timestamp) <= self.max_dt else None


def _pose16(T, where: str) -> tuple[float, ...]:
    a = np.asarray(T, dtype=np.float64)
    if a.size != 16:
        raise ValueError(f"{where}: a pose must be 16 numbers (4x4 row-major camera-to-world), got {a.size}")
    return tuple(float(v) for v in a.reshape(-1))


def read_device_poses(path: str | Path, max_dt: float = 0.02) -> DevicePoses:
    """A device-pose file -> :class:`DevicePoses`.

    - TUM trajectory (``.txt``, ``.tum``): ``timestamp tx ty tz qx qy qz qw`` per line (``#`` comments), matched to the
      frames by timestamp;
    - JSON: a list (or ``{"frames": [...]}``) of objects with ``T_wc`` (16 floats row-major, or 4 rows of 4) and
      ``frame`` (frame number in the video / folder listing) or ``timestamp`` (seconds, the frames' clock), and
      optionally ``gravity`` [3], ``confidence`` and ``tracking_state``.
    """
    import json

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"device-pose file not found: {path}")
    by_index: dict[int, DeviceSample] = {}
    stamps: list[float] = []
    samples: list[DeviceSample] = []
    if path.suffix.lower() == ".json":
        data = json.loads(path.read_text())
        rows = data.get("frames") if isinstance(data, dict) else data
        if not isinstance(rows, list):
            raise ValueError(f"{path}: expected a JSON list of poses or {{\"frames\": [...]}}")
        for n, r in enumerate(rows):
            where = f"{path} entry {n}"
            if not isinstance(r, dict) or "T_wc" not in r:
                raise ValueError(f"{where}: each entry needs T_wc and a frame or timestamp")
            g = r.get("gravity")
            sample = DeviceSample(_pose16(r["T_wc"], where), None if g is None else tuple(float(v) for v in g),
                                  None if r.get("confidence") is None else float(r["confidence"]),
                                  r.get("tracking_state"))
            if "frame" in r:
                by_index[int(r["frame"])] = sample
            elif "timestamp" in r:
                stamps.append(float(r["timestamp"]))
                samples.append(sample)
            else:
                raise ValueError(f"{where}: each entry needs a frame number or a timestamp")
    else:
        for line_no, line in enumerate(path.read_text().splitlines(), 1):
            parts = line.split()
            if not parts or line.lstrip().startswith("#"):
                continue
            if len(parts) != 8:
                raise ValueError(f"{path}:{line_no}: a TUM line is 'timestamp tx ty tz qx qy qz qw', got {len(parts)} "
                                 "fields")
            v = [float(x) for x in parts]
            qx, qy, qz, qw = v[4:]
            nq = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
            if not nq > 0:
                raise ValueError(f"{path}:{line_no}: zero quaternion")
            qx, qy, qz, qw = qx / nq, qy / nq, qz / nq, qw / nq
            R = [[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                 [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                 [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]]
            T = [*R[0], v[1], *R[1], v[2], *R[2], v[3], 0.0, 0.0, 0.0, 1.0]
            stamps.append(v[0])
            samples.append(DeviceSample(tuple(T)))
    out = DevicePoses(by_index, np.array(stamps, np.float64), samples, path, max_dt)
    if not len(out):
        raise ValueError(f"{path}: no device poses in the file")
    return out


def output_size(width: int, height: int, resize: Resize) -> tuple[int, int]:
    """The frame size after ``resize``: ``None`` keeps it, an int is the longer side, ``(w, h)`` is exact."""
    if resize is None:
        return width, height
    if isinstance(resize, int):
        if resize <= 0:
            raise ValueError(f"resize must be positive, got {resize}")
        s = resize / max(width, height)
        return max(1, round(width * s)), max(1, round(height * s))
    w, h = (int(v) for v in resize)
    if w <= 0 or h <= 0:
        raise ValueError(f"resize must be positive, got {resize}")
    return w, h


class FrameSubsampler:
    """Keeps frames so that the kept rate is at most ``fps``: a frame is kept when its timestamp reaches the next
    tick of a ``1/fps`` clock started at the first frame. ``fps=None`` keeps everything."""

    def __init__(self, fps: float | None):
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        self.period = None if fps is None else 1.0 / fps
        self._next: float | None = None

    def keep(self, timestamp: float) -> bool:
        if self.period is None:
            return True
        eps = 1e-6 * self.period
        if self._next is None:
            self._next = timestamp + self.period
            return True
        if timestamp + eps >= self._next:
            # advance the clock past this frame without drifting (several ticks may be skipped on a gap)
            n = math.floor((timestamp + eps - self._next) / self.period) + 1
            self._next += n * self.period
            return True
        return False


def _native_intrinsics(intrinsics: CameraIntrinsics | str | Path | None, native: tuple[int, int],
                       hfov_deg: float) -> CameraIntrinsics:
    """The camera at the frames' own resolution: the calibration (scaled if it was made at another resolution of
    the same aspect ratio) or a field-of-view guess."""
    if intrinsics is None:
        return CameraIntrinsics.from_fov(native[0], native[1], hfov_deg)
    if not isinstance(intrinsics, CameraIntrinsics):
        intrinsics = CameraIntrinsics.from_yaml(intrinsics)
    if (intrinsics.width, intrinsics.height) != native:
        a_cal, a_img = intrinsics.width / intrinsics.height, native[0] / native[1]
        if abs(a_cal - a_img) > 0.01 * a_img:
            raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} but the frames are "
                             f"{native[0]}x{native[1]} (different aspect ratio)")
        intrinsics = intrinsics.scaled(*native)
    return intrinsics


class FrameSource:
    """Common part of the sources: size, intrinsics, subsampling, resizing. Iterate it for :class:`SourceFrame`."""

    path: Path
    native_size: tuple[int, int]
    native_fps: float
    size: tuple[int, int]
    intrinsics: CameraIntrinsics

    def __init__(self, fps: float | None, resize: Resize, intrinsics, hfov_deg: float,
                 device_poses: str | Path | DevicePoses | None = None):
        self.fps = fps
        self.resize = resize
        #: device poses attached to the frames (``SourceFrame.device``), when a file was given
        self.device_poses = read_device_poses(device_poses) if isinstance(device_poses, (str, Path)) else device_poses
        self.size = output_size(*self.native_size, resize)
        native_k = _native_intrinsics(intrinsics, self.native_size, hfov_deg)
        self._undistort_maps = None
        if native_k.has_distortion:  # frames are undistorted at their own resolution, then resized
            import cv2

            K = np.array([[native_k.fx, 0, native_k.cx], [0, native_k.fy, native_k.cy], [0, 0, 1]])
            self._undistort_maps = cv2.initUndistortRectifyMap(K, np.array(native_k.distortion), None, K,
                                                               self.native_size, cv2.CV_32FC1)
        #: intrinsics of the frames this source yields (pinhole: undistorted, resized)
        self.intrinsics = native_k.undistorted().scaled(*self.size)
        #: (source_index, reason) of the files the last iteration could not read and skipped
        self.unreadable: list[tuple[int, str]] = []

    @property
    def intrinsics_guessed(self) -> bool:
        return self.intrinsics.guessed

    def _raw(self) -> Iterator[tuple[int, float, np.ndarray | None, object]]:
        """(source_index, timestamp, BGR image or None, lazy loader) for every frame in order."""
        raise NotImplementedError

    def _load(self, handle) -> np.ndarray:
        raise NotImplementedError

    def __iter__(self) -> Iterator[SourceFrame]:
        import cv2

        sub = FrameSubsampler(self.fps)
        k = 0
        self.unreadable = []
        for source_index, ts, bgr, handle in self._raw():
            if not sub.keep(ts):
                continue
            if bgr is None:
                try:
                    bgr = self._load(handle)
                except ValueError as exc:  # a corrupt or vanished file: skipped, so the rest still streams; the
                    self.unreadable.append((source_index, str(exc)))  # seqs stay those of the readable frames
                    continue
            if bgr.ndim == 2:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
            elif bgr.shape[2] == 4:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGRA2RGB)
            else:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            if self._undistort_maps is not None:
                rgb = cv2.remap(rgb, *self._undistort_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            if (rgb.shape[1], rgb.shape[0]) != self.size:
                shrink = self.size[0] < rgb.shape[1]
                rgb = cv2.resize(rgb, self.size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            dev = None if self.device_poses is None else self.device_poses.lookup(source_index, float(ts))
            yield SourceFrame(k, source_index, float(ts), np.ascontiguousarray(rgb), dev)
            k += 1

    def estimated_length(self) -> int | None:
        """How many frames iteration will give (exact for folders, from the container's frame count for videos)."""
        n = self._native_count()
        if n is None:
            return None
        if self.fps is None or self.fps >= self.native_fps:
            return n
        return max(1, math.ceil(n * self.fps / self.native_fps - 1e-9))

    def _native_count(self) -> int | None:
        return None

    def describe(self) -> str:
        sub = self.fps and self.fps < self.native_fps
        fps = f"{self.native_fps:.3g} fps" + (f" -> {self.fps:g} fps" if sub else "")
        size = f"{self.native_size[0]}x{self.native_size[1]}" + (
            f" -> {self.size[0]}x{self.size[1]}" if self.size != self.native_size else "")
        return f"{self.path} ({size}, {fps})"


class VideoSource(FrameSource):
    """Frames of a video file, timestamps ``frame_number / fps`` of the container."""

    def __init__(self, path: str | Path, fps: float | None = None, resize: Resize = None,
                 intrinsics: CameraIntrinsics | str | Path | None = None, hfov_deg: float = DEFAULT_HFOV_DEG):
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"video file not found: {self.path}")
        cap = cv2.VideoCapture(str(self.path))
        try:
            ok, first = cap.read() if cap.isOpened() else (False, None)
            if not ok or first is None:
                raise ValueError(f"OpenCV cannot read frames from {self.path}")
            native_fps = cap.get(cv2.CAP_PROP_FPS)
            self.native_fps = float(native_fps) if native_fps and math.isfinite(native_fps) and native_fps > 0 else 30.0
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            self._count = count if count > 0 else None
        finally:
            cap.release()
        self.native_size = (int(first.shape[1]), int(first.shape[0]))
        super().__init__(fps, resize, intrinsics, hfov_deg)

    def _native_count(self) -> int | None:
        return self._count

    def _raw(self):
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while True:
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    break
                yield i, i / self.native_fps, bgr, None
                i += 1
        finally:
            cap.release()


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def _float_or_none(s: str) -> float | None:
    try:
        v = float(s)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


class ImageFolderSource(FrameSource):
    """Images of a folder in natural name order. Timestamps come from the names when they are all numbers (TUM
    style ``1305031102.175304.png``), else ``index / folder_fps``. A TUM sequence folder (with ``rgb.txt``) is read
    through its list."""

    def __init__(self, path: str | Path, fps: float | None = None, resize: Resize = None,
                 intrinsics: CameraIntrinsics | str | Path | None = None, hfov_deg: float = DEFAULT_HFOV_DEG,
                 folder_fps: float = DEFAULT_FOLDER_FPS):
        import cv2

        self.path = Path(path)
        if not self.path.is_dir():
            raise FileNotFoundError(f"image folder not found: {self.path}")
        files, stamps = self._listing(folder_fps)
        if not files:
            raise ValueError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in {self.path}")
        self.files, self.timestamps = files, stamps
        if len(stamps) > 1 and stamps[-1] > stamps[0]:
            self.native_fps = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        else:
            self.native_fps = folder_fps
        first = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
        if first is None:
            raise ValueError(f"OpenCV cannot read {files[0]}")
        self.native_size = (int(first.shape[1]), int(first.shape[0]))
        if intrinsics is None and (self.path / "intrinsics.yaml").is_file():
            intrinsics = self.path / "intrinsics.yaml"
        super().__init__(fps, resize, intrinsics, hfov_deg)

    def _listing(self, folder_fps: float) -> tuple[list[Path], list[float]]:
        rgb_txt = self.path / "rgb.txt"
        if rgb_txt.is_file():
            files, stamps = [], []
            for line in rgb_txt.read_text().splitlines():
                parts = line.split()
                if len(parts) >= 2 and not line.lstrip().startswith("#") and _float_or_none(parts[0]) is not None:
                    stamps.append(float(parts[0]))
                    files.append(self.path / parts[1])
            return files, stamps
        files = sorted((p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()),
                       key=_natural_key)
        parsed = [_float_or_none(p.stem) for p in files]
        if files and all(v is not None for v in parsed) and all(b > a for a, b in zip(parsed, parsed[1:])):
            return files, [float(v) for v in parsed]  # type: ignore[arg-type]
        return files, [i / folder_fps for i in range(len(files))]

    def _native_count(self) -> int | None:
        return len(self.files)

    def estimated_length(self) -> int | None:
        sub = FrameSubsampler(self.fps)
        return sum(1 for t in self.timestamps if sub.keep(t))

    def _raw(self):
        for i, (f, t) in enumerate(zip(self.files, self.timestamps)):
            yield i, t, None, f

    def _load(self, handle) -> np.ndarray:
        import cv2

        img = cv2.imread(str(handle), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"OpenCV cannot read {handle}")
        if img.dtype != np.uint8:
            img = cv2.convertScaleAbs(img, alpha=255.0 / max(1, int(img.max())))
        return img


def open_source(path: str | Path, fps: float | None = None, resize: Resize = None,
                intrinsics: CameraIntrinsics | str | Path | None = None,
                hfov_deg: float = DEFAULT_HFOV_DEG, device_poses: str | Path | None = None) -> FrameSource:
    """A :class:`VideoSource` for a file, an :class:`ImageFolderSource` for a folder; ``device_poses`` a file of
    device poses (:func:`read_device_poses`) attached to the frames."""
    p = Path(path)
    src = ImageFolderSource(p, fps=fps, resize=resize, intrinsics=intrinsics, hfov_deg=hfov_deg) if p.is_dir() \
        else VideoSource(p, fps=fps, resize=resize, intrinsics=intrinsics, hfov_deg=hfov_deg)
    if device_poses is not None:
        src.device_poses = read_device_poses(device_poses)
    return src


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: float = 30.0) -> Path:
    """Write RGB frames to a video file (mp4v for .mp4, MJPG for .avi) — handy for tests and demos."""
    import cv2

    path = Path(path)
    h, w = frames[0].shape[:2]
    fourcc = cv2.VideoWriter_fourcc(*("MJPG" if path.suffix.lower() == ".avi" else "mp4v"))
    writer = cv2.VideoWriter(str(path), fourcc, float(fps), (w, h))
    if not writer.isOpened():
        raise ValueError(f"OpenCV cannot write video {path}")
    try:
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path
