"""A folder of images (sorted by name) as a sequence, without ground truth.

Intrinsics: ``intrinsics.yaml`` in the folder (see :mod:`.tum`), else a guess from a 60 degree horizontal field of view
(``intrinsics_guessed`` is then True and the reason is in ``intrinsics_note``). Timestamps: the file names when every
stem is a number (TUM style), else index / 30 s.
"""

from __future__ import annotations

from pathlib import Path

from ..camera import Intrinsics
from .base import Dataset, RawFrame
from .io import IMAGE_EXTENSIONS, read_image_rgb, read_intrinsics_yaml

GUESS_HFOV_DEG = 60.0


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


class ImageFolderDataset(Dataset):
    def __init__(self, root: str | Path, *, size=None, max_frames=None, stride=1, undistort=True, fps: float = 30.0):
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"image folder not found: {root}")
        files = sorted(p.name for p in root.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())
        if not files:
            raise FileNotFoundError(f"{root}: no images ({', '.join(IMAGE_EXTENSIONS)})")
        self.root = root
        self.name = f"images:{root.name}"
        self._files = files
        stems = [Path(f).stem for f in files]
        if all(_is_number(s) for s in stems):
            self._times = [float(s) for s in stems]
        else:
            self._times = [i / fps for i in range(len(files))]
        if (root / "intrinsics.yaml").is_file():
            native = read_intrinsics_yaml(root / "intrinsics.yaml")[0]
            self.intrinsics_guessed = False
            self.intrinsics_note = f"from {root / 'intrinsics.yaml'}"
        else:
            h, w = read_image_rgb(root / files[0]).shape[:2]
            native = Intrinsics.from_fov(w, h, GUESS_HFOV_DEG)
            self.intrinsics_guessed = True
            self.intrinsics_note = (f"guessed from a {GUESS_HFOV_DEG:.0f} degree horizontal field of view "
                                    f"(no intrinsics.yaml in {root})")
        super().__init__(native, len(files), size=size, max_frames=max_frames, stride=stride, undistort=undistort)

    def _raw_timestamp(self, r: int) -> float:
        return self._times[r]

    def _raw_name(self, r: int) -> str:
        return Path(self._files[r]).stem + ".png"

    def _raw_read(self, r: int) -> RawFrame:
        return RawFrame(read_image_rgb(self.root / self._files[r]))
