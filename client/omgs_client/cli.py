"""omgs-client: upload a video or image folder to an omgs server, then query, render and export its map.

    omgs-client upload walk.mp4 --fps 10 --intrinsics cam.yaml --out out/   # stream, refine, download
    omgs-client sessions
    omgs-client status SESSION
    omgs-client query SESSION "a red chair" --view last --out mask.png
    omgs-client query SESSION --point 160,120 --view frame:0 --out mask.png --overlay overlay.png
    omgs-client render SESSION --view last --output depth --colormap --out depth.png
    omgs-client export SESSION --out map.ply --trajectory traj.txt

Server and key: --server / --api-key or OMGS_SERVER / OMGS_API_KEY. --json prints one JSON document on stdout
(progress and messages go to stderr). Exit status: 0 ok, 1 server or input error, 2 bad arguments, 130 interrupted,
141 stdout closed early (e.g. piped into head).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shlex
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .camera import CameraIntrinsics
from .client import OmgsClient, QueryResult, make_view
from .errors import ConnectionFailed, OmgsError, StreamError
from .sources import VideoSource, open_source
from .stream import FrameError, Pose

EXIT_OK, EXIT_ERROR, EXIT_INTERRUPTED, EXIT_BROKEN_PIPE = 0, 1, 130, 141

#: what the 401 answer means for a user of this CLI (the server's own text speaks of HTTP headers)
AUTH_HINT = ("the server refused the API key: give it with --api-key KEY or the environment variable OMGS_API_KEY "
             "(a server started without OMGS_API_KEYS printed a generated key at start and keeps it in its "
             "DATA_DIR/api_key)")


class CliError(Exception):
    """A usage problem found after parsing (bad --view, missing file...)."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _emit(args, data: dict, text: str | None = None) -> None:
    if args.json:
        print(json.dumps(data, indent=2, default=_json_default), flush=True)
    elif text is not None:
        print(text, flush=True)


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _client(args) -> OmgsClient:
    return OmgsClient(args.server, args.api_key, timeout=args.timeout)


def _parse_resize(v):
    """``--resize``: None, or what :func:`_resize_arg` made of it (argparse already ran it on the text)."""
    if v is None or isinstance(v, (int, tuple)):
        return v
    return _resize_arg(v)


# argparse types: a bad value is refused with the option's name before anything is sent


def _positive_int(v: str) -> int:
    try:
        n = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {v!r}") from None
    if n <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {n}")
    return n


def _positive_float(v: str) -> float:
    try:
        x = float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {v!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {v}")
    return x


def _jpeg_quality(v: str) -> int:
    n = _positive_int(v)
    if n > 100:
        raise argparse.ArgumentTypeError(f"must be in 1..100, got {n}")
    return n


def _hfov(v: str) -> float:
    x = _positive_float(v)
    if not 1.0 < x < 179.0:
        raise argparse.ArgumentTypeError(f"must be in (1, 179) degrees, got {x:g}")
    return x


def _resize_arg(v: str) -> int | tuple[int, int]:
    if "x" in v.lower():
        w, _, h = v.lower().partition("x")
        try:
            return _positive_int(w), _positive_int(h)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"WxH needs two positive integers, got {v!r}") from None
    return _positive_int(v)


def _scale_arg(v: str) -> int | str:
    if v in ("coarsest", "finest"):
        return v
    try:
        n = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be coarsest, finest or a level 0..S-1, got {v!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be coarsest, finest or a level 0..S-1, got {n}")
    return n


# ------------------------------------------------------------------------------------------------------- views


def resolve_view(client: OmgsClient, session_id: str, spec: str | None) -> np.ndarray:
    """A ``--view`` to a [4, 4] pose: ``last`` / ``first`` / ``frame:N`` (N-th tracked frame of the trajectory,
    negative from the end), 16 comma-separated numbers (row-major), or a file holding 16 numbers."""
    spec = spec or "last"
    if spec in ("last", "first") or spec.startswith("frame:"):
        traj = client.trajectory(session_id)
        if len(traj) == 0:
            raise CliError("the session has no tracked frame yet, so there is no view to use; give --view as 16 "
                           "numbers")
        i = {"last": -1, "first": 0}.get(spec)
        if i is None:
            try:
                i = int(spec.split(":", 1)[1])
            except ValueError:
                raise CliError(f"bad --view {spec!r}: frame:N needs an integer") from None
        if not -len(traj) <= i < len(traj):
            raise CliError(f"--view {spec}: the trajectory has {len(traj)} frames")
        return traj.matrices()[i]
    p = Path(spec)
    text = p.read_text() if p.is_file() else spec
    try:
        vals = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise CliError(f"bad --view {spec!r}: last, first, frame:N, 16 numbers or a file of 16 numbers") from None
    if len(vals) != 16:
        raise CliError(f"--view needs 16 numbers (a 4x4 T_wc, row-major), got {len(vals)}")
    return np.asarray(vals, dtype=np.float64).reshape(4, 4)


def _view_size(client: OmgsClient, session_id: str, args) -> tuple[int, int]:
    if args.width and args.height:
        return args.width, args.height
    info = client.get_session(session_id)
    if info.intrinsics is None:
        raise CliError("the session has no intrinsics yet; give --width and --height")
    w, h = info.intrinsics.width, info.intrinsics.height
    if args.width:  # keep the aspect ratio
        return args.width, max(1, round(h * args.width / w))
    if args.height:
        return max(1, round(w * args.height / h)), args.height
    return w, h


# ------------------------------------------------------------------------------------------------------ upload


def _resume_command(argv: Sequence[str], session_id: str) -> str:
    """The upload command line again, with ``--resume SESSION`` (an old one replaced) and without the API key
    (it is a secret: give it again, or through ``OMGS_API_KEY``)."""
    out, skip = ["omgs-client"], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--resume", "--api-key"):
            skip = True
            continue
        if a.startswith(("--resume=", "--api-key=")):
            continue
        out.append(a)
    # an id from an older server may start with '-', which argparse would read as an option unless joined by '='
    resume = [f"--resume={session_id}"] if session_id.startswith("-") else ["--resume", session_id]
    return shlex.join([*out, *resume])


def _load_config(spec: str | None, sets: Sequence[str] = ()) -> dict | None:
    """``--config`` (a YAML / JSON file or inline JSON of engine config overrides, nested sections) merged with
    ``--set section.key=value`` pairs (value parsed as YAML)."""
    import yaml

    data: dict = {}
    if spec is not None:
        p = Path(spec)
        try:
            data = yaml.safe_load(p.read_text() if p.is_file() else spec)
        except yaml.YAMLError as e:
            raise CliError(f"--config {spec!r} is neither a YAML/JSON file nor inline JSON: {e}") from None
        if not isinstance(data, dict):
            raise CliError(f"--config must hold a mapping of config sections, got {type(data).__name__}")
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise CliError(f"--set {item!r}: expected section.key=value")
        node = data
        *parents, leaf = key.strip().split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise CliError(f"--set {item!r}: {part} is not a section")
        node[leaf] = yaml.safe_load(value)
    return data or None


def read_timestamps(path: str | Path) -> np.ndarray:
    """Seconds, one per source frame, in order: the first number of each line (a bare list, or TUM's
    ``rgb.txt`` / ``groundtruth.txt`` layout); blank lines and ``#`` comments skipped. Strictly increasing."""
    p = Path(path)
    if not p.is_file():
        raise CliError(f"--timestamps file not found: {p}")
    stamps = []
    for n, line in enumerate(p.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            t = float(line.replace(",", " ").split()[0])
        except ValueError:
            raise CliError(f"--timestamps {p} line {n}: not a number: {line[:40]!r}") from None
        if not math.isfinite(t):
            raise CliError(f"--timestamps {p} line {n}: not a finite number")
        stamps.append(t)
    a = np.asarray(stamps, dtype=np.float64)
    if len(a) == 0:
        raise CliError(f"--timestamps {p} holds no timestamp")
    if np.any(np.diff(a) <= 0):
        i = int(np.argmax(np.diff(a) <= 0))
        raise CliError(f"--timestamps {p}: timestamps must increase, entry {i + 2} ({a[i + 1]}) is not after "
                       f"entry {i + 1} ({a[i]})")
    return a


def _describe_intrinsics(src, intrinsics_file: str | None) -> None:
    k = src.intrinsics
    if k.guessed:
        _log(f"intrinsics: GUESSED ({k.describe()}); give --intrinsics FILE for a calibrated camera")
        return
    _log(f"intrinsics: {k.describe()}")
    native = CameraIntrinsics.from_yaml(intrinsics_file) if intrinsics_file else None
    if native is not None and native.has_distortion:
        _log(f"distortion: [{', '.join(f'{d:g}' for d in native.distortion)}] (OpenCV k1 k2 p1 p2 k3): frames are "
             "undistorted here before sending (same fx fy cx cy, black where no source pixel maps); the server "
             "gets pinhole frames and the intrinsics above")


def _session_config(args) -> dict | None:
    config = _load_config(args.config, args.set)
    if args.refine_seconds is not None:
        config = config or {}
        config.setdefault("mapping", {})["final_seconds"] = args.refine_seconds
    return config


def cmd_upload(args, argv: Sequence[str]) -> int:
    # everything the arguments decide is checked before a session is made
    src = open_source(args.path, fps=args.fps, resize=_parse_resize(args.resize), intrinsics=args.intrinsics,
                      device_poses=args.device_poses, hfov_deg=args.hfov)
    stamps = read_timestamps(args.timestamps) if args.timestamps else None
    config = None if args.resume else _session_config(args)
    if args.resume and (args.config or args.set or args.refine_seconds is not None):
        _log("note: --config / --set / --refine-seconds apply when a session is made; the resumed session keeps "
             "its own")
    n_native = src._native_count()
    if stamps is not None and n_native is not None and len(stamps) < n_native:
        raise CliError(f"--timestamps {args.timestamps} has {len(stamps)} timestamps, the source has {n_native} "
                       "frames (one timestamp per frame of the source, before --fps subsampling)")
    k = src.intrinsics
    _log(f"source: {src.describe()}")
    _describe_intrinsics(src, args.intrinsics)
    if stamps is not None:
        _log(f"timestamps: from {args.timestamps} ({len(stamps)}, {stamps[0]:.6f} .. {stamps[-1]:.6f})")
    elif isinstance(src, VideoSource):
        _log(f"timestamps: frame number / {src.native_fps:.3g} fps (the container's rate), from 0.0: the "
             "trajectory's times are not wall-clock times; give --timestamps FILE to score against ground truth")
    total = src.estimated_length()
    with _client(args) as c:
        if args.resume:
            info = c.get_session(args.resume)
            _log(f"resuming session {info.session_id} ({info.state}, {info.next_seq} frames answered so far)")
        else:
            info = c.create_session(name=args.name or Path(args.path).name, mode=args.mode, intrinsics=k,
                                    config=config)
            _log(f"session {info.session_id} created ({info.mode} mode)")
        sid = info.session_id
        out_dir = Path(args.out) if args.out else Path("omgs_out") / sid
        counts = {"pose": 0, "skipped": 0, "error": 0}
        status_hist: dict[str, int] = {}
        errors: list[dict] = []

        def _count(a) -> None:
            counts[a.kind] += 1
            if isinstance(a, Pose):
                status_hist[a.status] = status_hist.get(a.status, 0) + 1
            elif isinstance(a, FrameError) and len(errors) < 20:
                errors.append({"seq": a.seq, "code": a.code, "message": a.message})

        bar = None
        st = None
        start = 0
        t0 = time.monotonic()
        if args.resume and info.state in ("ready", "finalizing"):
            _log(f"session {sid} is already {info.state}: nothing left to stream")
            return _finish_upload(args, c, info, out_dir, k, {"answers": counts, "done": None})
        try:
            st = c.stream(sid, window=args.window, jpeg_quality=args.jpeg_quality)
            start = st.next_seq or 0
            if start:
                _log(f"the server has answered seqs below {start}: going on from frame {start}")
            from tqdm import tqdm

            bar = tqdm(total=total, initial=start, unit="frame", disable=args.no_progress or None, file=sys.stderr,
                       dynamic_ncols=True, desc="answered")

            def _progress() -> None:
                for a in st.poll_answers():
                    _count(a)
                    bar.update(1)
                s = st.stats
                bar.set_postfix_str(f"sent {start + s.sent}, answered {start + s.answered}, "
                                    f"{s.last_status or '-'}, {s.rate():.1f} fps"
                                    + (f", reconnects {s.reconnects}" if s.reconnects else ""), refresh=False)

            for f in src:
                if f.index < start:
                    continue
                if stamps is not None and f.source_index >= len(stamps):
                    raise CliError(f"--timestamps {args.timestamps} has {len(stamps)} timestamps, the source has "
                                   f"more frames (frame {f.source_index})")
                st.send(f.image, f.timestamp if stamps is None else float(stamps[f.source_index]),
                        device=f.device)
                _progress()
            st.send_end()
            for a in st.answers(timeout=args.answer_timeout):
                _count(a)
                bar.update(1)
                _progress()
            done = st.done
            bar.close()
            bar = None
            st.close()
            st = None
            elapsed = time.monotonic() - t0
            _log(f"stream done: {done.frames_received} frames answered ({done.frames_tracked} tracked, "
                 f"{done.frames_skipped} skipped, {done.frames_rejected} rejected), {done.keyframes} keyframes, "
                 f"{elapsed:.1f} s")
            if status_hist:  # 'initializing' frames: before the two-view initialisation found enough parallax
                _log("tracking status: " + ", ".join(f"{k} {v}" for k, v in sorted(status_hist.items())))
            if src.unreadable:
                _log(f"{len(src.unreadable)} file(s) could not be read and were not sent, first: "
                     f"{src.unreadable[0][1]}")
        except (KeyboardInterrupt, StreamError, ConnectionFailed) as exc:
            if bar is not None:
                bar.close()
                bar = None
            answered = None
            if st is not None:
                answered = start + st.stats.answered
                st.close()
                st = None
            resume = _resume_command(argv, sid)
            why = "interrupted" if isinstance(exc, KeyboardInterrupt) else f"stream failed: {exc}"
            _log(f"\n{why}\nsession {sid} is kept on the server"
                 + (f" ({answered} frames answered so far)" if answered is not None else "")
                 + f"; resume with (API key from OMGS_API_KEY or --api-key):\n  {resume}")
            _emit(args, {"session_id": sid, "interrupted": True, "reason": why, "resume": resume})
            return EXIT_INTERRUPTED if isinstance(exc, KeyboardInterrupt) else EXIT_ERROR
        finally:
            if bar is not None:
                bar.close()
            if st is not None:
                st.close()

        result: dict[str, Any] = {"answers": counts, "tracking_status": status_hist, "frame_errors": errors,
                                  "unreadable_files": [{"index": i, "error": e} for i, e in src.unreadable],
                                  "done": done.model_dump()}
        return _finish_upload(args, c, info, out_dir, k, result)


def _finish_upload(args, c: OmgsClient, info, out_dir: Path, k, result: dict) -> int:
    """Finalize (unless told not to) and download the trajectory and the map into ``out_dir``."""
    sid = info.session_id
    result = {"session_id": sid, "source": str(args.path), "intrinsics": k.to_dict(), "intrinsics_guessed": k.guessed,
              **result}
    if args.no_finalize:
        _emit(args, result, f"session {sid}: streamed, not finalized")
        return EXIT_OK
    if info.state != "ready":
        info = finalize_with_progress(args, c, sid)
        fr = info.final_refinement
        if fr is not None:
            result["final_refinement"] = fr.model_dump()
    out_dir.mkdir(parents=True, exist_ok=True)
    traj_path = c.save_trajectory(sid, out_dir / "trajectory.txt")
    map_path = c.export_map(sid, out_dir / "map.ply")
    session_json = out_dir / "session.json"
    poses = sum(1 for line in traj_path.read_text().splitlines() if line.strip() and not line.startswith("#"))
    result.update({"state": info.state, "keyframes": info.keyframes, "gaussians": info.gaussians,
                   "trajectory": str(traj_path), "trajectory_poses": poses, "map": str(map_path),
                   "map_bytes": map_path.stat().st_size})
    session_json.write_text(json.dumps({**result, "session": info.model_dump(mode="json")}, indent=2,
                                       default=_json_default))
    _emit(args, result, f"session {sid} ready: {info.keyframes} keyframes, {info.gaussians} Gaussians\n"
                        f"  trajectory: {traj_path} ({_poses_note(poses, result)})\n  map:        {map_path}\n"
                        f"  summary:    {session_json}")
    return EXIT_OK


def _poses_note(poses: int, result: dict) -> str:
    """How many frames the trajectory poses, and why it can hold more than the stream answered as tracked: frames
    answered ``initializing`` (before the two-view initialisation found its parallax) are posed afterwards against
    the first map."""
    done = result.get("done") or {}
    received = done.get("frames_received")
    note = f"{poses} poses" if received is None else f"{poses} poses of {received} frames"
    waited = (result.get("tracking_status") or {}).get("initializing", 0)
    if waited and poses > done.get("frames_tracked", poses):
        note += f"; the {waited} frames answered 'initializing' were posed after the initialisation"
    return note


def finalize_with_progress(args, c: OmgsClient, sid: str):
    """``finalize`` (it blocks until the final refinement is over) on a thread, while this one polls the session's
    ``final_refinement`` progress into a second progress bar (iterations done of planned, seconds left)."""
    from tqdm import tqdm

    outcome: dict[str, Any] = {}

    def _run() -> None:
        try:
            outcome["info"] = c.finalize(sid, timeout=args.finalize_timeout)
        except BaseException as exc:  # noqa: BLE001 -- handed to the main thread
            outcome["error"] = exc

    worker = threading.Thread(target=_run, name="omgs-finalize", daemon=True)
    worker.start()
    _log("finalizing: draining the mapping queue, then the final map refinement")
    bar = None
    last = None
    try:
        with _client(args) as poll:
            while worker.is_alive():
                worker.join(0.5)
                if not worker.is_alive():
                    break
                try:
                    fr = poll.get_session(sid).final_refinement
                except (OmgsError, ConnectionFailed):
                    continue
                if fr is None:
                    continue
                last = fr
                if bar is None:
                    bar = tqdm(total=fr.iterations_planned, unit="it", disable=args.no_progress or None,
                               file=sys.stderr, dynamic_ncols=True, desc="refining")
                bar.total = fr.iterations_planned
                bar.n = fr.iterations_done
                budget = "" if fr.seconds_budget is None else f" (budget {fr.seconds_budget:g} s)"
                left = "" if fr.seconds_left is None else f"~{fr.seconds_left:.0f} s left"
                bar.set_postfix_str(left + budget, refresh=False)
                bar.refresh()
    finally:
        if bar is not None:
            bar.close()
    worker.join()
    if "error" in outcome:
        raise outcome["error"]
    info = outcome["info"]
    fr = info.final_refinement or last
    if fr is not None:
        why = "" if fr.iterations_done >= fr.iterations_planned else \
            f", stopped by the {fr.seconds_budget:g} s budget (mapping.final_seconds, --refine-seconds)"
        _log(f"final refinement: {fr.iterations_done} of {fr.iterations_planned} iterations in "
             f"{fr.seconds_elapsed:.1f} s{why}")
    return info


# --------------------------------------------------------------------------------------------- other commands


def _session_row(s) -> str:
    return (f"{s.session_id}  {s.state:<10} {s.mode:<6} frames {s.frames_received:>6} (tracked {s.frames_tracked}) "
            f"keyframes {s.keyframes:>4} gaussians {s.gaussians:>8}  {s.name or ''}")


def cmd_sessions(args) -> int:
    with _client(args) as c:
        sessions = c.list_sessions()
    _emit(args, {"sessions": [s.model_dump(mode="json") for s in sessions]},
          "\n".join(_session_row(s) for s in sessions) if sessions else "no sessions")
    return EXIT_OK


def cmd_status(args) -> int:
    with _client(args) as c:
        if args.session is None:
            h = c.health()
            _emit(args, h.model_dump(mode="json"),
                  f"{c.server}: {h.status}, version {h.version}, protocol {h.protocol}, device {h.device}, "
                  f"{h.sessions} sessions")
            return EXIT_OK
        s = c.get_session(args.session)
    lines = [_session_row(s)]
    if s.intrinsics is not None:
        k = s.intrinsics
        lines.append(f"  intrinsics fx={k.fx:.1f} fy={k.fy:.1f} cx={k.cx:.1f} cy={k.cy:.1f} {k.width}x{k.height}")
    lines.append(f"  next seq {s.next_seq}, skipped {s.frames_skipped}, rejected {s.frames_rejected}")
    for name, t in s.timings_ms.items():
        pct = "".join(f", {k} {v:.1f} ms" for k, v in (("p50", t.p50), ("p95", t.p95)) if v is not None)
        lines.append(f"  {name}: {t.count} x, mean {t.mean:.1f} ms{pct}, last {t.last:.1f} ms")
    if s.scale_levels is not None:
        lines.append(f"  point-query scale levels: 0 (finest) .. {s.scale_levels - 1} (coarsest)")
    fr = s.final_refinement
    if fr is not None:
        budget = "no time limit" if fr.seconds_budget is None else f"budget {fr.seconds_budget:g} s"
        lines.append(f"  final refinement: {fr.iterations_done} of {fr.iterations_planned} iterations, "
                     f"{fr.seconds_elapsed:.1f} s ({budget})" + ("" if fr.done or fr.seconds_left is None else f", ~{fr.seconds_left:.0f} s left"))
    if s.backends:
        lines.append("  backends: " + ", ".join(f"{k}={v}" for k, v in s.backends.items()))
    if s.error:
        lines.append(f"  error: {s.error}")
    _emit(args, s.model_dump(mode="json"), "\n".join(lines))
    return EXIT_OK


def _query_summary(r: QueryResult) -> dict:
    return {"count": r.count, "bbox_min": r.bbox_min, "bbox_max": r.bbox_max, "centroid": r.centroid,
            "mask_pixels": r.response.mask_pixels,
            "mask_size": None if r.mask is None else [int(r.mask.shape[1]), int(r.mask.shape[0])]}


def _scale_level(c: OmgsClient, session_id: str, spec: int | str) -> int:
    """``--scale``: a level, or ``coarsest`` / ``finest`` of the session's S levels (``scale_levels``)."""
    if spec == "finest":
        return 0
    levels = c.get_session(session_id).scale_levels
    if spec == "coarsest":
        if levels is None:  # an older server that does not say: its default S = 4
            return 3
        return levels - 1
    if levels is not None and spec >= levels:
        raise CliError(f"--scale {spec}: the session has {levels} scale levels, 0 (finest) .. {levels - 1} "
                       "(coarsest)")
    return int(spec)


def overlay_image(rgb: np.ndarray, mask: np.ndarray, point: tuple[int, int] | None = None,
                  colour: tuple[int, int, int] = (255, 40, 40), alpha: float = 0.5) -> np.ndarray:
    """The render ``rgb`` [H, W, 3] with ``mask`` [H, W] tinted over it (same size), its outline drawn, and the
    clicked ``point`` marked: an 8-bit RGB picture of what a query selected."""
    import cv2

    if mask.shape != rgb.shape[:2]:
        raise ValueError(f"mask {mask.shape[1]}x{mask.shape[0]} and render {rgb.shape[1]}x{rgb.shape[0]} differ")
    out = rgb.astype(np.float32)
    m = mask.astype(bool)
    out[m] = (1 - alpha) * out[m] + alpha * np.asarray(colour, np.float32)
    out = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, [c for c in contours if cv2.contourArea(c) >= 16], -1, colour, 1)  # not every speck
    if point is not None:
        r = max(3, round(min(rgb.shape[:2]) / 60))
        cv2.circle(out, point, r, (255, 255, 255), 2)
        cv2.circle(out, point, r, (0, 0, 0), 1)
    return out


def _write_rgb_png(path: str | Path, rgb: np.ndarray) -> Path:
    import cv2

    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise CliError(f"cannot write {path}")
    return path


def cmd_query(args) -> int:
    if (args.text is None) == (args.point is None):
        raise CliError("give a text query or --point X,Y (exactly one)")
    point = None
    if args.point is not None:
        try:
            point = tuple(int(v) for v in args.point.split(","))
        except ValueError:
            point = ()
        if len(point) != 2:
            raise CliError(f"bad --point {args.point!r}: X,Y in pixels")
    with _client(args) as c:
        need_view = point is not None or args.out is not None or args.view is not None or args.overlay is not None
        T = resolve_view(c, args.session, args.view) if need_view else None
        w, h = _view_size(c, args.session, args) if T is not None else (None, None)
        view = make_view(T, w, h) if T is not None else None
        want_mask = args.out is not None or args.overlay is not None
        scale = None
        if point is not None:
            x, y = point
            if not (0 <= x < w and 0 <= y < h):
                raise CliError(f"--point {x},{y} is outside the {w}x{h} view")
            scale = _scale_level(c, args.session, args.scale)
            r = c.query_point(args.session, T, x, y, scale=scale, view=view, return_mask=want_mask)
        else:
            r = c.query_text(args.session, args.text, view=view, return_mask=want_mask)
        rgb = c.render(args.session, T, w, h, output="rgb") if args.overlay else None
    data = _query_summary(r)
    if scale is not None:
        data["scale"] = scale
    text = f"{r.count} Gaussians selected" + ("" if scale is None else f" at scale level {scale}")
    if r.centroid is not None:
        text += f", centroid {np.round(r.centroid, 3).tolist()}, box {np.round(r.bbox_min, 3).tolist()} .. " \
                f"{np.round(r.bbox_max, 3).tolist()}"
    if want_mask and r.mask_png is None:
        raise CliError("the server sent no mask for this query")
    if args.out:
        r.save_mask(args.out)
        data["mask"] = args.out
        text += f"\nmask ({r.response.mask_pixels} pixels, {w}x{h}) written to {args.out}"
    if args.overlay:
        _write_rgb_png(args.overlay, overlay_image(rgb, r.mask, point))
        data["overlay"] = args.overlay
        text += f"\noverlay on the {w}x{h} render written to {args.overlay}"
    _emit(args, data, text)
    return EXIT_OK


def depth_preview(depth_mm: np.ndarray) -> np.ndarray:
    """A 16-bit depth render [H, W] -> an 8-bit RGB picture [H, W, 3] (OpenCV's turbo map: near red, far blue;
    empty pixels black), stretched over the 1st..99th percentile of the covered pixels."""
    import cv2

    d = depth_mm.astype(np.float64)
    covered = d > 0
    out = np.zeros((*d.shape, 3), np.uint8)
    if not covered.any():
        return out
    lo, hi = np.percentile(d[covered], [1, 99])
    t = np.clip((d - lo) / max(hi - lo, 1e-9), 0, 1)
    u8 = np.rint(255 * (1 - t)).astype(np.uint8)  # near -> 255 (red end of turbo)
    bgr = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)
    out[covered] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)[covered]
    return out


@contextlib.contextmanager
def _ticker(args, label: str):
    """While a long server call runs: an elapsed-seconds line on stderr (tqdm), and the time taken at the end."""
    from tqdm import tqdm

    bar = tqdm(total=None, desc=label, bar_format="{desc}: {elapsed}", file=sys.stderr,
               disable=args.no_progress or None)
    stop = threading.Event()

    def _tick() -> None:
        while not stop.wait(1.0):
            bar.refresh()

    t = threading.Thread(target=_tick, daemon=True)
    t.start()
    t0 = time.monotonic()
    try:
        yield
    finally:
        stop.set()
        t.join()
        bar.close()
    if time.monotonic() - t0 >= 2.0:
        _log(f"{label}: {time.monotonic() - t0:.1f} s")


def cmd_render(args) -> int:
    if args.output == "relevancy" and not args.text:
        raise CliError("--output relevancy needs --text")
    if args.colormap and args.output != "depth":
        raise CliError("--colormap is for --output depth")
    with _client(args) as c:
        T = resolve_view(c, args.session, args.view)
        w, h = _view_size(c, args.session, args)
        with _ticker(args, f"rendering {args.output} {w}x{h} on the server"):
            png = c.render(args.session, T, w, h, output=args.output, text=args.text, as_png=True)
    out = Path(args.out)
    data: dict[str, Any] = {"out": str(out), "width": w, "height": h, "output": args.output}
    text = f"{args.output} render {w}x{h} written to {out}"
    if args.colormap:
        from .encoding import decode_image

        depth = decode_image(png)
        _write_rgb_png(out, depth_preview(depth))
        covered = depth[depth > 0]
        data["depth_range_mm"] = None if covered.size == 0 else [int(covered.min()), int(covered.max())]
        text += " (8-bit colour preview: near red, far blue, empty black; the 16-bit depth: run without --colormap)"
    else:
        out.write_bytes(png)
        if args.output == "depth":
            text += (" (16-bit PNG: map units x 1000, 0 = empty; a monocular map has an arbitrary scale, so these "
                     "are metres only after a Sim(3) alignment to ground truth; --colormap for a preview)")
    data["bytes"] = out.stat().st_size
    _emit(args, data, text)
    return EXIT_OK


def cmd_export(args) -> int:
    map_out = args.out if args.out is not None else (None if args.trajectory else "map.ply")
    targets = [p for p in (map_out, args.trajectory) if p is not None]
    if not args.force:
        taken = [p for p in targets if Path(p).exists()]
        if taken:
            raise CliError(f"{', '.join(taken)} already exist{'s' if len(taken) == 1 else ''}: give --force to "
                           "overwrite, or another path")
    data: dict[str, Any] = {}
    lines = []
    with _client(args) as c:
        if map_out is not None:
            m = c.export_map(args.session, map_out)
            data.update({"map": str(m), "map_bytes": m.stat().st_size})
            lines.append(f"map written to {m} ({m.stat().st_size} bytes)")
        if args.trajectory:
            t = c.save_trajectory(args.session, args.trajectory)
            data["trajectory"] = str(t)
            lines.append(f"trajectory written to {t}")
    _emit(args, data, "\n".join(lines))
    return EXIT_OK


def cmd_finalize(args) -> int:
    with _client(args) as c:
        s = finalize_with_progress(args, c, args.session)
    _emit(args, s.model_dump(mode="json"), _session_row(s))
    return EXIT_OK


def cmd_delete(args) -> int:
    with _client(args) as c:
        c.delete_session(args.session)
    _emit(args, {"deleted": args.session}, f"session {args.session} deleted")
    return EXIT_OK


# ----------------------------------------------------------------------------------------------------- parser


SCALE_HELP = ("scale level of a point query: 0 .. S-1, or finest (0) / coarsest (S-1, the default). S is the "
              "session's semantics.scale_levels (4 by default; 'omgs-client status' shows it). A pixel lies in masks "
              "of every size; level 0 selects what the smallest mask around it holds (a part of an object), S-1 "
              "what the largest holds (a whole object, or a surface such as the floor), the levels between sit at "
              "quantiles of the mask sizes seen in the keyframes")


def build_parser() -> argparse.ArgumentParser:
    def server_args(suppress: bool) -> argparse.ArgumentParser:
        # the same flags before and after the command; after it, unset ones must not override those before it
        d = (lambda v: argparse.SUPPRESS) if suppress else (lambda v: v)
        common = argparse.ArgumentParser(add_help=False)
        g = common.add_argument_group("server")
        g.add_argument("--server", default=d(os.environ.get("OMGS_SERVER")),
                       help="server URL (env OMGS_SERVER; default http://127.0.0.1:8000)")
        g.add_argument("--api-key", default=d(os.environ.get("OMGS_API_KEY")),
                       help="API key (env OMGS_API_KEY); a server started without OMGS_API_KEYS printed its "
                            "generated key and keeps it in DATA_DIR/api_key")
        g.add_argument("--timeout", type=_positive_float, default=d(120.0),
                       help="seconds per HTTP request (default 120)")
        g.add_argument("--json", action="store_true", default=d(False), help="print one JSON document on stdout")
        return common

    common = server_args(suppress=True)
    p = argparse.ArgumentParser(prog="omgs-client", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                parents=[server_args(suppress=False)])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def view_args(sp):
        sp.add_argument("--view", help="camera: last (default), first, frame:N, 16 numbers T_wc, or a file of them")
        sp.add_argument("--width", type=_positive_int, help="view width in pixels (default: the session's; "
                        "with only --height, the session's aspect ratio)")
        sp.add_argument("--height", type=_positive_int, help="view height in pixels (default: the session's)")

    u = sub.add_parser("upload", parents=[common], help="stream a video / image folder, finalize, download",
                       description="Stream a video or an image folder to a new session, run the final map "
                                   "refinement, and download trajectory.txt, map.ply and session.json.")
    u.add_argument("path", help="video file or image folder (a TUM sequence folder works too)")
    u.add_argument("--fps", type=_positive_float, help="subsample to at most this frame rate")
    u.add_argument("--resize", type=_resize_arg, help="longer side in pixels (e.g. 320) or WxH")
    u.add_argument("--intrinsics", help="YAML with fx fy cx cy width height and optional distortion [k1, k2, p1, "
                   "p2, k3] (OpenCV; frames are then undistorted here before sending); without it they are guessed "
                   "from --hfov")
    u.add_argument("--hfov", type=_hfov, default=60.0, help="horizontal field of view for the guess (degrees, "
                   "default 60)")
    u.add_argument("--timestamps", metavar="FILE", help="one time in seconds per frame of the source (before --fps), "
                   "first number of each line (TUM rgb.txt works); a video's frames otherwise get frame number / "
                   "container fps, from 0")
    u.add_argument("--device-poses", metavar="FILE", help="the device's own poses of the frames (ARKit / ARCore): a "
                   "TUM trajectory or a JSON list, see docs/device-poses.md; sent as priors with the frames")
    u.add_argument("--out", help="folder for trajectory.txt, map.ply, session.json (default omgs_out/SESSION)")
    u.add_argument("--name", help="session name (default: the file name)")
    u.add_argument("--mode", choices=["upload", "live"], default="upload",
                   help="upload (default): every frame is tracked, the client waits for the server (flow "
                        "control); live: the server skips frames it cannot keep up with, as for a camera")
    u.add_argument("--config", help="engine config overrides for the session: YAML/JSON file or inline JSON")
    u.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="one engine config override, e.g. mapping.final_iterations=50 (repeatable)")
    u.add_argument("--refine-seconds", type=_positive_float, metavar="S",
                   help="time budget of the final map refinement (mapping.final_seconds; default 60 s): it stops "
                        "after mapping.final_iterations (300) or S seconds, whichever comes first")
    u.add_argument("--jpeg-quality", type=_jpeg_quality, default=90,
                   help="JPEG quality 1..100 of the frames sent (default 90; lower sends less, with artefacts)")
    u.add_argument("--window", type=_positive_int, default=32, help="most frames in flight (the server may lower it)")
    u.add_argument("--resume", metavar="SESSION", help="go on with an interrupted upload of the same source")
    u.add_argument("--no-finalize", action="store_true", help="stop after streaming")
    u.add_argument("--no-progress", action="store_true", help="no progress bars")
    u.add_argument("--answer-timeout", type=_positive_float, default=600.0,
                   help="seconds to wait for any one answer")
    u.add_argument("--finalize-timeout", type=_positive_float, default=1800.0,
                   help="seconds to wait for finalize (the drain of the mapping queue plus the final refinement) "
                        "before giving up; the session stays and can be finalized later (default 1800)")

    sub.add_parser("sessions", parents=[common], help="list sessions")
    s = sub.add_parser("status", parents=[common], help="a session's status (or the server's, without SESSION)")
    s.add_argument("session", nargs="?")

    q = sub.add_parser("query", parents=[common], help="text or point query -> selection (and a mask PNG)")
    q.add_argument("session")
    q.add_argument("text", nargs="?", help='e.g. "a red chair" (needs an image-text model on the server)')
    q.add_argument("--point", help="X,Y pixel on the view (point query, no language model needed)")
    q.add_argument("--scale", type=_scale_arg, default="coarsest", help=SCALE_HELP)
    q.add_argument("--out", help="write the mask on the view to this PNG (8-bit, 255 = selected)")
    q.add_argument("--overlay", metavar="PNG", help="write the mask tinted over an RGB render of the view, at the "
                   "view's size (the clicked point marked)")
    view_args(q)

    r = sub.add_parser("render", parents=[common], help="render a view of the map to a PNG")
    r.add_argument("session")
    r.add_argument("--output", choices=["rgb", "depth", "features", "relevancy"], default="rgb",
                   help="rgb (8-bit colour); depth (16-bit PNG, map units x 1000, 0 = empty: black in most viewers, "
                        "see --colormap); features (PCA colouring of the semantic features); relevancy (8-bit, "
                        "needs --text)")
    r.add_argument("--colormap", action="store_true", help="with --output depth: write an 8-bit colour preview "
                   "(near red, far blue, empty black) instead of the 16-bit depth")
    r.add_argument("--text", help="text for --output relevancy")
    r.add_argument("--out", required=True, help="PNG file")
    r.add_argument("--no-progress", action="store_true", help="no elapsed-time line while the server renders")
    view_args(r)

    e = sub.add_parser("export", parents=[common], help="download the map (PLY) and / or the trajectory",
                       description="Download the map and / or the trajectory. Existing files are not overwritten "
                                   "without --force.")
    e.add_argument("session")
    e.add_argument("--out", metavar="PLY", help="the map's file: binary 3DGS PLY with the semantic feature fields "
                   "(default map.ply; with only --trajectory no map is written)")
    e.add_argument("--trajectory", metavar="TXT", help="the TUM trajectory's file (timestamp tx ty tz qx qy qz qw)")
    e.add_argument("--force", action="store_true", help="overwrite existing files")

    f = sub.add_parser("finalize", parents=[common], help="final refinement; state ready")
    f.add_argument("session")
    f.add_argument("--finalize-timeout", type=_positive_float, default=1800.0,
                   help="seconds to wait for the final refinement (default 1800)")
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    d = sub.add_parser("delete", parents=[common], help="stop and remove a session")
    d.add_argument("session")
    return p


_COMMANDS = {"sessions": cmd_sessions, "status": cmd_status, "query": cmd_query, "render": cmd_render,
             "export": cmd_export, "finalize": cmd_finalize, "delete": cmd_delete}


def _validation_text(exc) -> str:
    return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'value'}: {e['msg']}" for e in exc.errors())


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # OpenCV's FFmpeg backend prints its own complaints ("moov atom not found") before omgs can say what is wrong
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    args = build_parser().parse_args(argv)
    from pydantic import ValidationError

    try:
        try:
            if args.command == "upload":
                return cmd_upload(args, argv)
            return _COMMANDS[args.command](args)
        except OmgsError as e:
            msg = AUTH_HINT if e.code == "unauthorized" else str(e)
            _log(f"error: {msg}")
            if args.json:
                print(json.dumps({"error": {"code": e.code, "message": e.message if e.code != "unauthorized"
                                            else AUTH_HINT, "status": e.status}}), flush=True)
            return EXIT_ERROR
        except (CliError, FileNotFoundError, ValueError, ValidationError) as e:
            msg = _validation_text(e) if isinstance(e, ValidationError) else str(e)
            _log(f"error: {msg}")
            if args.json:
                print(json.dumps({"error": {"code": "usage", "message": msg, "status": None}}), flush=True)
            return EXIT_ERROR
        except KeyboardInterrupt:
            _log("interrupted")
            return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader of stdout went away (| head): no traceback; stdout goes to /dev/null so the interpreter's
        # final flush does not fail again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
