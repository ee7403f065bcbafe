"""Device-pose files beside an image folder (``omgs-client upload --device-poses``): TUM and JSON, matched to the
frames, and the fields the streamer sends."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from omgs_client import protocol as P
from omgs_client.sources import DeviceSample, open_source, read_device_poses


def _folder(tmp_path, n=4):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(n):
        cv2.imwrite(str(d / f"{1000.0 + i / 30:.6f}.png"), np.full((24, 32, 3), 40 * i, np.uint8))
    return d


def test_tum_and_json_device_poses_attach_to_their_frames(tmp_path):
    d = _folder(tmp_path)
    tum = tmp_path / "poses.txt"
    # frame 1 (t = 1000.0333) turned 90 degrees about z, 1 m along x; frame 3 has no pose
    tum.write_text("# timestamp tx ty tz qx qy qz qw\n"
                   "1000.000000 0 0 0 0 0 0 1\n"
                   f"{1000 + 1 / 30:.6f} 1 0 0 0 0 0.7071068 0.7071068\n"
                   f"{1000 + 2 / 30:.6f} 2 0 0 0 0 0 1\n")
    frames = list(open_source(d, intrinsics=None, device_poses=tum))
    assert [f.device is not None for f in frames] == [True, True, True, False]
    T = np.array(frames[1].device.T_wc).reshape(4, 4)
    assert np.allclose(T[:3, 3], [1, 0, 0]) and np.allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    js = tmp_path / "poses.json"
    js.write_text(json.dumps({"frames": [
        {"frame": 2, "T_wc": np.eye(4).tolist(), "gravity": [0, 1, 0], "confidence": 0.5,
         "tracking_state": "limited"}]}))
    frames = list(open_source(d, device_poses=js))
    assert [f.device is not None for f in frames] == [False, False, True, False]
    fields = frames[2].device.message_fields()
    msg = P.FrameMessage(seq=2, timestamp=1.0, image=b"x", **fields)
    assert msg.device_pose == [float(v) for v in np.eye(4).ravel()] and msg.device_tracking_state == "limited"
    assert msg.gravity == [0.0, 1.0, 0.0] and msg.device_confidence == 0.5


def test_bad_device_pose_files_say_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError, match="device-pose file"):
        read_device_poses(tmp_path / "none.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1.0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="bad.txt:1.*timestamp tx ty tz qx qy qz qw"):
        read_device_poses(bad)
    js = tmp_path / "bad.json"
    js.write_text(json.dumps([{"frame": 0, "T_wc": [1, 2, 3]}]))
    with pytest.raises(ValueError, match="16 numbers"):
        read_device_poses(js)
    js.write_text(json.dumps([{"T_wc": np.eye(4).tolist()}]))
    with pytest.raises(ValueError, match="frame number or a timestamp"):
        read_device_poses(js)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="no device poses"):
        read_device_poses(empty)
    assert DeviceSample(tuple(np.eye(4).ravel())).message_fields()["gravity"] is None
