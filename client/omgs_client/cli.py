"""``omgs-client``: upload a video or image folder to an omgs server, then query, render and export its map.

    omgs-client upload walk.mp4 --fps 10 --intrinsics cam.yaml --out out/   # stream, finalize, download
    omgs-client sessions
    omgs-client status SESSION
    omgs-client query SESSION "a red chair" --view last --out mask.png
    omgs-client query SESSION --point 160,120 --view frame:0 --out mask.png
    omgs-client render SESSION --view last --output depth --out depth.png
    omgs-client export SESSION --out map.ply --trajectory traj.txt

Server and key: ``--server`` / ``--api-key`` or ``OMGS_SERVER`` / ``OMGS_API_KEY``. ``--json`` prints one JSON
document on stdout (progress and messages go to stderr). Exit status: 0 ok, 1 server or input error, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .client import OmgsClient, QueryResult, make_view
from .errors import ConnectionFailed, OmgsError, StreamError
from .sources import open_source
from .stream import FrameError, Pose

EXIT_OK, EXIT_ERROR, EXIT_INTERRUPTED = 0, 1, 130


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


def _parse_resize(v: str | None):
    if v is None:
        return None
    if "x" in v.lower():
        w, h = v.lower().split("x", 1)
        return int(w), int(h)
    return int(v)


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


def cmd_upload(args, argv: Sequence[str]) -> int:
    src = open_source(args.path, fps=args.fps, resize=_parse_resize(args.resize), intrinsics=args.intrinsics,
                      device_poses=args.device_poses,
                      hfov_deg=args.hfov)
    k = src.intrinsics
    _log(f"source: {src.describe()}")
    if k.guessed:
        _log(f"intrinsics: GUESSED ({k.describe()}); give --intrinsics FILE for a calibrated camera")
    else:
        _log(f"intrinsics: {k.describe()}")
    total = src.estimated_length()
    with _client(args) as c:
        if args.resume:
            info = c.get_session(args.resume)
            _log(f"resuming session {info.session_id} ({info.state}, {info.next_seq} frames answered so far)")
        else:
            info = c.create_session(name=args.name or Path(args.path).name, mode=args.mode, intrinsics=k,
                                    config=_load_config(args.config, args.set))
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
                st.send(f.image, f.timestamp, device=f.device)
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
        _log("finalizing (final map refinement)...")
        info = c.finalize(sid, timeout=args.finalize_timeout)
    out_dir.mkdir(parents=True, exist_ok=True)
    traj_path = c.save_trajectory(sid, out_dir / "trajectory.txt")
    map_path = c.export_map(sid, out_dir / "map.ply")
    session_json = out_dir / "session.json"
    result.update({"state": info.state, "keyframes": info.keyframes, "gaussians": info.gaussians,
                   "trajectory": str(traj_path), "map": str(map_path), "map_bytes": map_path.stat().st_size})
    session_json.write_text(json.dumps({**result, "session": info.model_dump(mode="json")}, indent=2,
                                       default=_json_default))
    _emit(args, result, f"session {sid} ready: {info.keyframes} keyframes, {info.gaussians} Gaussians\n"
                        f"  trajectory: {traj_path}\n  map:        {map_path}\n  summary:    {session_json}")
    return EXIT_OK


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


def cmd_query(args) -> int:
    if (args.text is None) == (args.point is None):
        raise CliError("give a text query or --point X,Y (exactly one)")
    with _client(args) as c:
        need_view = args.point is not None or args.out is not None or args.view is not None
        T = resolve_view(c, args.session, args.view) if need_view else None
        view = make_view(T, *_view_size(c, args.session, args)) if T is not None else None
        if args.point is not None:
            try:
                x, y = (int(v) for v in args.point.split(","))
            except ValueError:
                raise CliError(f"bad --point {args.point!r}: X,Y in pixels") from None
            r = c.query_point(args.session, T, x, y, scale=args.scale, view=view, return_mask=args.out is not None)
        else:
            r = c.query_text(args.session, args.text, view=view, return_mask=args.out is not None)
    data = _query_summary(r)
    text = f"{r.count} Gaussians selected"
    if r.centroid is not None:
        text += f", centroid {np.round(r.centroid, 3).tolist()}, box {np.round(r.bbox_min, 3).tolist()} .. " \
                f"{np.round(r.bbox_max, 3).tolist()}"
    if args.out:
        if r.mask_png is None:
            raise CliError("the server sent no mask for this query")
        r.save_mask(args.out)
        data["mask"] = args.out
        text += f"\nmask ({r.response.mask_pixels} pixels) written to {args.out}"
    _emit(args, data, text)
    return EXIT_OK


def cmd_render(args) -> int:
    if args.output == "relevancy" and not args.text:
        raise CliError("--output relevancy needs --text")
    with _client(args) as c:
        T = resolve_view(c, args.session, args.view)
        w, h = _view_size(c, args.session, args)
        png = c.render(args.session, T, w, h, output=args.output, text=args.text, as_png=True)
    out = Path(args.out)
    out.write_bytes(png)
    _emit(args, {"out": str(out), "width": w, "height": h, "output": args.output, "bytes": len(png)},
          f"{args.output} render {w}x{h} written to {out}")
    return EXIT_OK


def cmd_export(args) -> int:
    with _client(args) as c:
        m = c.export_map(args.session, args.out)
        data: dict[str, Any] = {"map": str(m), "map_bytes": m.stat().st_size}
        text = f"map written to {m} ({m.stat().st_size} bytes)"
        if args.trajectory:
            t = c.save_trajectory(args.session, args.trajectory)
            data["trajectory"] = str(t)
            text += f"\ntrajectory written to {t}"
    _emit(args, data, text)
    return EXIT_OK


def cmd_finalize(args) -> int:
    with _client(args) as c:
        s = c.finalize(args.session, timeout=args.finalize_timeout)
    _emit(args, s.model_dump(mode="json"), _session_row(s))
    return EXIT_OK


def cmd_delete(args) -> int:
    with _client(args) as c:
        c.delete_session(args.session)
    _emit(args, {"deleted": args.session}, f"session {args.session} deleted")
    return EXIT_OK


# ----------------------------------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    def server_args(suppress: bool) -> argparse.ArgumentParser:
        # the same flags before and after the command; after it, unset ones must not override those before it
        d = (lambda v: argparse.SUPPRESS) if suppress else (lambda v: v)
        common = argparse.ArgumentParser(add_help=False)
        g = common.add_argument_group("server")
        g.add_argument("--server", default=d(os.environ.get("OMGS_SERVER")),
                       help="server URL (env OMGS_SERVER; default http://127.0.0.1:8000)")
        g.add_argument("--api-key", default=d(os.environ.get("OMGS_API_KEY")), help="API key (env OMGS_API_KEY)")
        g.add_argument("--timeout", type=float, default=d(120.0), help="seconds per HTTP request (default 120)")
        g.add_argument("--json", action="store_true", default=d(False), help="print one JSON document on stdout")
        return common

    common = server_args(suppress=True)
    p = argparse.ArgumentParser(prog="omgs-client", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                parents=[server_args(suppress=False)])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def view_args(sp):
        sp.add_argument("--view", help="camera: last (default), first, frame:N, 16 numbers T_wc, or a file of them")
        sp.add_argument("--width", type=int, help="view width (default: the session's)")
        sp.add_argument("--height", type=int, help="view height (default: the session's)")

    u = sub.add_parser("upload", parents=[common], help="stream a video / image folder, finalize, download")
    u.add_argument("path", help="video file or image folder (a TUM sequence folder works too)")
    u.add_argument("--fps", type=float, help="subsample to at most this frame rate")
    u.add_argument("--resize", help="longer side in pixels (e.g. 320) or WxH")
    u.add_argument("--intrinsics", help="YAML with fx fy cx cy width height (else guessed from --hfov)")
    u.add_argument("--hfov", type=float, default=60.0, help="horizontal field of view for the guess (degrees)")
    u.add_argument("--device-poses", metavar="FILE", help="the device's own poses of the frames (ARKit / ARCore): a "
                   "TUM trajectory or a JSON list, see docs/device-poses.md; sent as priors with the frames")
    u.add_argument("--out", help="folder for trajectory.txt, map.ply, session.json (default omgs_out/SESSION)")
    u.add_argument("--name", help="session name (default: the file name)")
    u.add_argument("--mode", choices=["upload", "live"], default="upload")
    u.add_argument("--config", help="engine config overrides for the session: YAML/JSON file or inline JSON")
    u.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="one engine config override, e.g. mapping.final_iterations=50 (repeatable)")
    u.add_argument("--jpeg-quality", type=int, default=90)
    u.add_argument("--window", type=int, default=32, help="most frames in flight (the server may lower it)")
    u.add_argument("--resume", metavar="SESSION", help="go on with an interrupted upload of the same source")
    u.add_argument("--no-finalize", action="store_true", help="stop after streaming")
    u.add_argument("--no-progress", action="store_true")
    u.add_argument("--answer-timeout", type=float, default=600.0, help="seconds to wait for any one answer")
    u.add_argument("--finalize-timeout", type=float, default=1800.0)

    sub.add_parser("sessions", parents=[common], help="list sessions")
    s = sub.add_parser("status", parents=[common], help="a session's status (or the server's, without SESSION)")
    s.add_argument("session", nargs="?")

    q = sub.add_parser("query", parents=[common], help="text or point query -> selection (and a mask PNG)")
    q.add_argument("session")
    q.add_argument("text", nargs="?", help='e.g. "a red chair" (needs an image-text model on the server)')
    q.add_argument("--point", help="X,Y pixel on the view (point query, no language model needed)")
    q.add_argument("--scale", type=int, default=0, help="scale level of a point query (0 finest)")
    q.add_argument("--out", help="write the mask on the view to this PNG")
    view_args(q)

    r = sub.add_parser("render", parents=[common], help="render a view of the map to a PNG")
    r.add_argument("session")
    r.add_argument("--output", choices=["rgb", "depth", "features", "relevancy"], default="rgb")
    r.add_argument("--text", help="text for --output relevancy")
    r.add_argument("--out", required=True, help="PNG file")
    view_args(r)

    e = sub.add_parser("export", parents=[common], help="download the map (PLY) and the trajectory")
    e.add_argument("session")
    e.add_argument("--out", default="map.ply")
    e.add_argument("--trajectory", help="also write the TUM trajectory here")

    f = sub.add_parser("finalize", parents=[common], help="final refinement; state ready")
    f.add_argument("session")
    f.add_argument("--finalize-timeout", type=float, default=1800.0)
    d = sub.add_parser("delete", parents=[common], help="stop and remove a session")
    d.add_argument("session")
    return p


_COMMANDS = {"sessions": cmd_sessions, "status": cmd_status, "query": cmd_query, "render": cmd_render,
             "export": cmd_export, "finalize": cmd_finalize, "delete": cmd_delete}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        if args.command == "upload":
            return cmd_upload(args, argv)
        return _COMMANDS[args.command](args)
    except OmgsError as e:
        _log(f"error: {e}")
        if args.json:
            print(json.dumps({"error": {"code": e.code, "message": e.message, "status": e.status}}))
        return EXIT_ERROR
    except (CliError, FileNotFoundError, ValueError) as e:
        _log(f"error: {e}")
        if args.json:
            print(json.dumps({"error": {"code": "usage", "message": str(e), "status": None}}))
        return EXIT_ERROR
    except KeyboardInterrupt:
        _log("interrupted")
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
