"""Writers: a sequence in the TUM RGB-D layout (with labels, instances and classes.json), or as an mp4."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..base import Dataset
from .scene import CLASS_NAMES


def write_tum(seq: Dataset, out_dir: str | Path) -> Path:
    """Write ``seq`` in the TUM RGB-D layout plus labels/ and instances/ (uint16 PNG, 65535 = none) and classes.json."""
    import cv2

    from ...io.tum import write_tum as write_traj
    from ..io import write_label_png

    out = Path(out_dir)
    for sub in ("rgb", "depth", "labels", "instances"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    rgb_lines = ["# color images", "# timestamp filename"]
    depth_lines = ["# depth maps", "# timestamp filename"]
    ts, poses = [], []
    for f in seq:
        name = f"{f.timestamp:.6f}.png"
        cv2.imwrite(str(out / "rgb" / name), f.image[:, :, ::-1])
        rgb_lines.append(f"{f.timestamp:.6f} rgb/{name}")
        if f.depth is not None:
            d = np.clip(np.round(f.depth * 5000.0), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(out / "depth" / name), d)
            depth_lines.append(f"{f.timestamp:.6f} depth/{name}")
        for sub, a in (("labels", f.labels), ("instances", f.instances)):
            if a is not None:
                write_label_png(out / sub / name, a)
        if f.gt_T_wc is not None:
            ts.append(f.timestamp)
            poses.append(f.gt_T_wc)
    (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if poses:
        write_traj(out / "groundtruth.txt", np.array(ts), np.stack(poses))
    k = seq.intrinsics
    (out / "intrinsics.yaml").write_text(
        f"# synthetic pinhole camera ({seq.name})\nwidth: {k.width}\nheight: {k.height}\nfx: {k.fx!r}\nfy: {k.fy!r}\n"
        f"cx: {k.cx!r}\ncy: {k.cy!r}\ndistortion: []\ndepth_scale: 5000.0\n")
    meta: dict = {"class_names": seq.class_names or []}
    scene = getattr(seq, "scene", None)
    if scene is not None:
        meta["instances"] = [{"id": 0, "class": "floor"}, {"id": 1, "class": "ceiling"}] + [
            {"id": i, "class": "wall"} for i in range(2, 6)] + [
            {"id": o.instance_id, "class": CLASS_NAMES[o.class_id], "shape": o.shape,
             "center": [round(float(c), 6) for c in o.center], "half_extents": [round(float(c), 6) for c in o.half],
             **({"on": o.on} if o.on >= 0 else {})}
            for o in scene.objects]
    (out / "classes.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out


def write_video(seq: Dataset, path: str | Path, fps: float = 30.0) -> Path:
    """Write the RGB frames as an mp4 (codec ``mp4v``); raises RuntimeError when OpenCV cannot open the writer."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    k = seq.intrinsics
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (k.width, k.height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write an mp4v video to {path}")
    try:
        for f in seq:
            writer.write(np.ascontiguousarray(f.image[:, :, ::-1]))
    finally:
        writer.release()
    return path
