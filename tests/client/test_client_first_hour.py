"""What a new user meets in the first hour, run as they would: the ``omgs-client`` and ``omgs-server`` commands
against a real CPU-mode server (one for the module) on loopback.

Covered: the final refinement's time budget and its progress (session status, the CLI's second progress bar,
``--refine-seconds``); arguments refused before anything is made (``--width -5`` / ``0``, ``--fps 0``, a bad
``--timestamps`` file); one-line errors (a broken video, a taken port, a wrong key, ``| head``); the 409 of a text
query saying where the model is configured; depth previews, point-query overlays, export without overwriting, a
trajectory-only export, video timestamps from a file; help texts.
"""

from __future__ import annotations

import fcntl
import json
import os
import pty
import select
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from client_live_server import API_KEY
from omgs_client import OmgsClient, open_source
from omgs_client.cli import build_parser

N_FRAMES, W, H = 24, 160, 120
FAST = ["--set", "mapping.iterations_per_keyframe=3"]
# far more iterations than any budget below allows: the time budget is what stops the refinement
ENDLESS = ["--set", "mapping.final_iterations=1000000"]


def _exe(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def _cli(server, *argv: str, key: str = API_KEY, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([_exe("omgs-client"), *argv, "--server", server.url, "--api-key", key],
                          capture_output=True, text=True, timeout=timeout, **kw)


def _in_pty(cmd: list[str], timeout: float = 300) -> tuple[int, str, str]:
    """Run ``cmd`` with stderr on a pseudo-terminal (progress bars show only on a terminal); (rc, stderr text,
    stdout text)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 160, 0, 0))  # a 0-column terminal shows no bar
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    chunks: list[bytes] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r, _, _ = select.select([master], [], [], 0.2)
        if r:
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed its end
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    os.close(master)
    out, _ = proc.communicate(timeout=30)
    return proc.returncode, b"".join(chunks).decode(errors="replace"), out


@pytest.fixture(scope="module")
def uploaded(server, video, tmp_path_factory):
    """One upload through the CLI with stderr on a terminal, an 8 s refinement budget and a timestamps file: (summary,
    output folder, what it printed (stderr, then stdout), timestamps, seconds)."""
    out = tmp_path_factory.mktemp("upload")
    path, yaml = video
    stamps = 1305031229.5 + 0.04 * np.arange(N_FRAMES)
    ts_file = out.parent / "times.txt"
    ts_file.write_text("# timestamp filename\n" + "".join(f"{t:.6f} rgb/{i}.png\n" for i, t in enumerate(stamps)))
    t0 = time.monotonic()
    rc, err, stdout = _in_pty([_exe("omgs-client"), "upload", str(path), "--intrinsics", str(yaml), "--out", str(out),
                       "--timestamps", str(ts_file), "--refine-seconds", "8", *FAST, *ENDLESS,
                       "--server", server.url, "--api-key", API_KEY])
    assert rc == 0, err[-3000:] + server.log_tail()
    summary = json.loads((out / "session.json").read_text())
    return summary, out, err + stdout, stamps, time.monotonic() - t0


def _sid(uploaded) -> str:
    return uploaded[0]["session_id"]


# ------------------------------------------------------------------------------------------ final refinement


def test_upload_shows_refinement_progress_and_keeps_to_the_budget(uploaded):
    summary, _, err, _, _ = uploaded
    assert "answered" in err and "refining" in err  # the stream's bar, then the refinement's
    assert "tracking status: " in err and "tracking " in err.split("tracking status: ")[1]
    assert "s left" in err
    fr = summary["final_refinement"]
    assert fr["done"] and fr["seconds_budget"] == 8.0 and fr["iterations_planned"] == 1_000_000
    assert 1 <= fr["iterations_done"] < fr["iterations_planned"]
    # the budget is checked before each iteration: it is overrun by one iteration at most
    assert 8.0 <= fr["seconds_elapsed"] < 8.0 + 30.0
    assert "stopped by the 8 s budget" in err


def test_the_summary_counts_every_posed_frame(uploaded):
    """Frames answered 'initializing' (before the two-view initialisation) are posed afterwards against the first
    map: the summary says how many poses the trajectory holds, and why that is more than the frames tracked live."""
    summary, out, err, _, _ = uploaded
    lines = [ln for ln in (out / "trajectory.txt").read_text().splitlines() if ln.strip()]
    assert summary["trajectory_poses"] == len(lines) == N_FRAMES
    assert f"({N_FRAMES} poses of {N_FRAMES} frames" in err
    waited = summary["tracking_status"].get("initializing", 0)
    assert summary["done"]["frames_tracked"] <= N_FRAMES - waited
    assert (f"the {waited} frames answered 'initializing' were posed after the initialisation" in err) == (waited > 0)


def test_session_status_reports_progress_while_refining(server, video):
    """The SDK view of it: ``final_refinement`` in the session status grows while finalize runs."""
    path, yaml = video
    src = open_source(path, intrinsics=yaml)
    with OmgsClient(server.url, API_KEY) as c:
        sid = c.create_session(name="progress", intrinsics=src.intrinsics,
                               config={"mapping": {"iterations_per_keyframe": 3, "final_iterations": 1_000_000,
                                                   "final_seconds": 4.0}}).session_id
        with c.stream(sid) as st:
            for f in src:
                st.send(f.image, f.timestamp)
            st.send_end()
            list(st.answers(timeout=120))
        assert c.get_session(sid).final_refinement is None  # not started yet
        result = {}
        worker = threading.Thread(target=lambda: result.setdefault("info", c.finalize(sid, timeout=300)))
        worker.start()
        seen = []
        with OmgsClient(server.url, API_KEY) as poll:
            while worker.is_alive():
                fr = poll.get_session(sid).final_refinement
                if fr is not None and not fr.done:
                    seen.append(fr)
                time.sleep(0.2)
        worker.join()
        final = result["info"].final_refinement
        c.delete_session(sid)
    assert seen, "no progress was visible while finalize ran"
    assert all(f.seconds_budget == 4.0 and f.iterations_planned == 1_000_000 for f in seen)
    assert [f.iterations_done for f in seen] == sorted(f.iterations_done for f in seen)
    assert all(0.0 <= f.seconds_left <= 4.0 for f in seen)
    assert final.done and final.seconds_left == 0.0 and final.iterations_done >= seen[-1].iterations_done
    assert final.seconds_elapsed >= 4.0 and final.iterations_done < final.iterations_planned


# ------------------------------------------------------------------------------------------- bad arguments


@pytest.mark.parametrize("argv, says", [
    (["render", "S", "--width", "-5", "--height", "240", "--out", "x.png"], "--width: must be a positive integer"),
    (["render", "S", "--width", "0", "--height", "0", "--out", "x.png"], "--width: must be a positive integer"),
    (["query", "S", "--point", "1,1", "--height", "0"], "--height: must be a positive integer"),
    (["upload", "clip.mp4", "--fps", "0"], "--fps: must be a positive number"),
    (["upload", "clip.mp4", "--jpeg-quality", "101"], "--jpeg-quality: must be in 1..100"),
    (["upload", "clip.mp4", "--refine-seconds", "-1"], "--refine-seconds: must be a positive number"),
    (["query", "S", "--point", "1,1", "--scale", "-1"], "--scale: must be coarsest, finest or a level"),
])
def test_bad_arguments_are_refused_by_name(server, argv, says):
    proc = _cli(server, *argv)
    assert proc.returncode == 2 and says in proc.stderr
    assert "Traceback" not in proc.stderr and "pydantic" not in proc.stderr


def test_nothing_is_created_before_the_arguments_are_checked(server, video, tmp_path):
    path, _ = video
    with OmgsClient(server.url, API_KEY) as c:
        before = {s.session_id for s in c.list_sessions()}
    decreasing = tmp_path / "t.txt"
    decreasing.write_text("0.0\n0.5\n0.4\n")
    short = tmp_path / "short.txt"
    short.write_text("0.0\n0.1\n")
    for argv, says in ((["--fps", "0"], "--fps"), (["--timestamps", str(decreasing)], "must increase"),
                       (["--timestamps", str(short)], f"has 2 timestamps, the source has {N_FRAMES} frames"),
                       (["--timestamps", str(tmp_path / "none.txt")], "not found")):
        proc = _cli(server, "upload", str(path), *argv)
        assert proc.returncode in (1, 2) and says in proc.stderr, proc.stderr
    with OmgsClient(server.url, API_KEY) as c:
        assert {s.session_id for s in c.list_sessions()} == before


def test_a_broken_video_is_one_line_of_omgs(server, tmp_path, video):
    path, _ = video
    bad = tmp_path / "broken.mp4"
    data = path.read_bytes()
    bad.write_bytes(data[: len(data) // 2])  # an mp4 whose index (moov atom) is cut off
    proc = _cli(server, "upload", str(bad))
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [f"error: OpenCV cannot read frames from {bad}"]


# ---------------------------------------------------------------------------------------- one-line errors


def test_stdout_closed_early_is_no_traceback(server, uploaded):
    proc = subprocess.Popen([_exe("omgs-client"), "sessions", "--json", "--server", server.url, "--api-key",
                             API_KEY], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # as `| head` does once it has its lines
    err = proc.stderr.read().decode()
    proc.wait(60)
    assert proc.returncode == 141 and "Traceback" not in err and "BrokenPipe" not in err


def test_a_wrong_key_points_at_the_cli_settings(server):
    proc = _cli(server, "sessions", key="not-the-key")
    assert proc.returncode == 1
    assert "OMGS_API_KEY" in proc.stderr and "--api-key" in proc.stderr and "Authorization" not in proc.stderr


def test_server_on_a_taken_port_says_so_in_one_line(server, tmp_path):
    t0 = time.monotonic()
    proc = subprocess.run([_exe("omgs-server"), "--port", str(server.port), "--data-dir", str(tmp_path / "d")],
                          capture_output=True, text=True, timeout=120, env={**os.environ, "OMGS_API_KEYS": "x"})
    assert proc.returncode == 2
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    assert len(lines) == 1 and f"cannot listen on 127.0.0.1:{server.port}" in lines[0], lines
    assert "Address already in use" in lines[0] and "--port" in lines[0]
    assert not (tmp_path / "d").exists() and time.monotonic() - t0 < 60


def test_text_query_refusal_says_where_the_model_is_set(server, uploaded):
    proc = _cli(server, "query", _sid(uploaded), "a computer monitor")
    assert proc.returncode == 1 and "text_queries_unavailable" in proc.stderr
    for hint in ("omgs weights fetch clip-vit-b16", "OMGS_ENGINE_CONFIG", "--engine-config",
                 "cannot set it"):
        assert hint in proc.stderr, hint


# ------------------------------------------------------------------------------------------------ outputs


def test_depth_preview_next_to_the_16_bit_depth(server, uploaded, tmp_path):
    sid = _sid(uploaded)
    raw, vis = tmp_path / "d16.png", tmp_path / "dvis.png"
    proc = _cli(server, "render", sid, "--output", "depth", "--out", str(raw))
    assert proc.returncode == 0 and "arbitrary scale" in proc.stdout
    proc = _cli(server, "render", sid, "--output", "depth", "--colormap", "--out", str(vis), "--json")
    assert proc.returncode == 0, proc.stderr
    d16 = cv2.imread(str(raw), cv2.IMREAD_UNCHANGED)
    rgb = cv2.imread(str(vis), cv2.IMREAD_UNCHANGED)
    assert d16.dtype == np.uint16 and d16.shape == (H, W)
    assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    covered = d16 > 0
    assert covered.any() and (rgb[~covered] == 0).all() and (rgb[covered].max(axis=1) > 0).all()
    # near and far get different colours: the preview spans the depth range
    near, far = np.unravel_index(np.argmin(np.where(covered, d16, 65535)), d16.shape), \
        np.unravel_index(np.argmax(d16), d16.shape)
    assert np.abs(rgb[near].astype(int) - rgb[far].astype(int)).sum() > 100
    assert json.loads(proc.stdout)["depth_range_mm"] == [int(d16[covered].min()), int(d16.max())]
    assert _cli(server, "render", sid, "--colormap", "--out", str(vis)).returncode == 1  # rgb has no colour map


def test_render_shows_that_it_is_waiting(server, uploaded, tmp_path):
    rc, err, _ = _in_pty([_exe("omgs-client"), "render", _sid(uploaded), "--width", "320", "--out",
                       str(tmp_path / "big.png"), "--server", server.url, "--api-key", API_KEY])
    assert rc == 0 and "rendering rgb 320x240 on the server" in err
    assert cv2.imread(str(tmp_path / "big.png")).shape == (240, 320, 3)


def _covered_pixel(server, sid: str, width: int, height: int) -> tuple[int, int]:
    with OmgsClient(server.url, API_KEY) as c:
        depth = c.render(sid, c.trajectory(sid).matrices()[-1], width, height, output="depth")
    ys, xs = np.nonzero(depth)
    i = int(np.argmin((xs - width / 2) ** 2 + (ys - height / 2) ** 2))
    return int(xs[i]), int(ys[i])


@pytest.mark.parametrize("width", [None, 80])
def test_point_query_overlay_at_the_render_size(server, uploaded, tmp_path, width):
    sid = _sid(uploaded)
    w, h = (W, H) if width is None else (width, width * H // W)
    x, y = _covered_pixel(server, sid, w, h)
    mask, overlay, rgb = tmp_path / "m.png", tmp_path / "o.png", tmp_path / "rgb.png"
    size = [] if width is None else ["--width", str(width)]
    proc = _cli(server, "query", sid, "--point", f"{x},{y}", "--out", str(mask), "--overlay", str(overlay), *size,
                "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    with OmgsClient(server.url, API_KEY) as c:
        assert data["scale"] == c.get_session(sid).scale_levels - 1  # the default is the coarsest level
    assert _cli(server, "render", sid, "--out", str(rgb), *size).returncode == 0
    m = cv2.imread(str(mask), cv2.IMREAD_UNCHANGED) > 127
    o = cv2.imread(str(overlay))
    r = cv2.imread(str(rgb))
    assert o.shape == r.shape == (h, w, 3) and m.shape == (h, w) and m.sum() == data["mask_pixels"] > 0
    differs = np.abs(o.astype(int) - r.astype(int)).sum(axis=2) > 0
    assert differs[m].mean() > 0.9  # the mask is tinted
    far = ~cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    far[max(0, y - 12):y + 13, max(0, x - 12):x + 13] = False  # the point's marker
    assert not differs[far].any()  # the rest is the render itself


def test_export_never_overwrites_without_force(server, uploaded, tmp_path):
    sid = _sid(uploaded)
    proc = _cli(server, "export", sid, cwd=tmp_path)
    assert proc.returncode == 0 and (tmp_path / "map.ply").read_bytes()[:4] == b"ply\n"
    (tmp_path / "map.ply").write_bytes(b"mine")
    proc = _cli(server, "export", sid, cwd=tmp_path)
    assert proc.returncode == 1 and "--force" in proc.stderr and (tmp_path / "map.ply").read_bytes() == b"mine"
    proc = _cli(server, "export", sid, "--force", cwd=tmp_path)
    assert proc.returncode == 0 and (tmp_path / "map.ply").read_bytes()[:4] == b"ply\n"
    # a trajectory alone: no map is written
    (tmp_path / "map.ply").unlink()
    proc = _cli(server, "export", sid, "--trajectory", "t.txt", cwd=tmp_path)
    assert proc.returncode == 0 and not (tmp_path / "map.ply").exists()
    assert (tmp_path / "t.txt").read_text() == (uploaded[1] / "trajectory.txt").read_text()
    assert _cli(server, "export", sid, "--trajectory", "t.txt", cwd=tmp_path).returncode == 1


def test_video_timestamps_come_from_the_file(uploaded, server, video):
    _, out, err, stamps, _ = uploaded
    rows = [r.split() for r in (out / "trajectory.txt").read_text().splitlines() if r.strip()]
    ts = np.array([float(r[0]) for r in rows])
    assert len(ts) >= 1 and np.isin(np.round(ts, 6), np.round(stamps, 6)).all()
    assert "timestamps: from" in err
    proc = _cli(server, "upload", str(video[0]), "--no-finalize", "--no-progress", "--name", "times")
    assert "not wall-clock times" in proc.stderr and "--timestamps" in proc.stderr


# --------------------------------------------------------------------------------------------------- help


def _actions(parser):
    for a in parser._actions:
        if hasattr(a, "choices") and isinstance(a.choices, dict):
            for sub in a.choices.values():
                yield from _actions(sub)
        else:
            yield parser, a


def test_every_option_has_help_and_no_markup():
    p = build_parser()
    texts = [p.format_help()]
    for parser, a in _actions(p):
        if a.option_strings and a.help != "==SUPPRESS==":
            assert a.help, f"{parser.prog} {a.option_strings} has no help"
        texts.append(parser.format_help())
    assert not [t for t in texts if "``" in t or ":class:" in t]
    query = [t for t in texts if t.startswith("usage: omgs-client query")][0]
    assert "coarsest" in query and "0 .." in query
    for opt in ("--mode", "--jpeg-quality", "--finalize-timeout", "--refine-seconds", "--timestamps"):
        assert opt in [t for t in texts if t.startswith("usage: omgs-client upload")][0]
    server_help = subprocess.run([_exe("omgs-server"), "--help"], capture_output=True, text=True).stdout
    assert "``" not in server_help and "omgs-server" in server_help


def test_status_shows_the_refinement_and_the_scale_levels(server, uploaded):
    proc = _cli(server, "status", _sid(uploaded))
    fr = uploaded[0]["final_refinement"]
    assert proc.returncode == 0
    assert f"final refinement: {fr['iterations_done']} of 1000000 iterations" in proc.stdout
    assert "(budget 8 s)" in proc.stdout and "scale levels: 0 (finest) .. 3 (coarsest)" in proc.stdout


def test_the_distortion_line_is_used_and_said(video, tmp_path):
    """A YAML with ``distortion``: the CLI says the frames are undistorted before sending (checked up to the point
    where it would reach a server: here none listens)."""
    from client_live_server import free_port

    path, yaml = video
    distorted = tmp_path / "cam.yaml"
    distorted.write_text(yaml.read_text() + "distortion: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]\n")
    proc = subprocess.run([_exe("omgs-client"), "upload", str(path), "--intrinsics", str(distorted),
                           "--server", f"http://127.0.0.1:{free_port()}", "--api-key", "k"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "cannot reach" in proc.stderr
    assert "distortion: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]" in proc.stderr
    assert "undistorted here before sending" in proc.stderr
    plain = subprocess.run([_exe("omgs-client"), "upload", str(path), "--intrinsics", str(yaml),
                            "--server", f"http://127.0.0.1:{free_port()}", "--api-key", "k"],
                           capture_output=True, text=True, timeout=120)
    assert "distortion" not in plain.stderr
    # the frames sent are the undistorted ones
    raw = next(iter(open_source(path, intrinsics=yaml))).image
    sent = next(iter(open_source(path, intrinsics=distorted))).image
    assert raw.shape == sent.shape and np.abs(raw.astype(int) - sent.astype(int)).mean() > 5
