"""omgs-server --host H --port P --device cpu|cuda --data-dir DIR: serve the mapping API with uvicorn.

Every other knob comes from OMGS_* environment variables (omgs_server.settings.ServerSettings; the table is in
docs/operations.md). Exit status 2: a setting, the engine config, the API keys, the device or the port
is unusable (said in one line, before anything starts).
"""

from __future__ import annotations

import argparse
import errno
import logging
import socket
import sys


def port_problem(host: str, port: int) -> str | None:
    """Why ``host:port`` cannot be listened on (taken, not an address of this machine...), or None when it can.
    Bound and released at once with SO_REUSEADDR, as uvicorn binds it (a port in TIME_WAIT is usable)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        return f"cannot resolve --host {host!r}: {exc.strerror}"
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
            s.listen(1)
        except OSError as exc:
            why = exc.strerror or str(exc)
            hint = " (another omgs-server or program is using it: stop it, or choose another --port / OMGS_PORT)" \
                if exc.errno == errno.EADDRINUSE else ""
            return f"cannot listen on {host}:{port}: {why}{hint}"
    return None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="omgs-server", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default=None, help="bind address (default OMGS_HOST or 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default OMGS_PORT or 8000)")
    p.add_argument("--device", choices=["cpu", "cuda", "auto"], default=None, help="engine device (default cpu)")
    p.add_argument("--data-dir", default=None, help="sessions, frames and checkpoints (default OMGS_DATA_DIR)")
    p.add_argument("--engine-config", default=None, help="YAML engine config every session starts from")
    p.add_argument("--engine", choices=["local", "ray"], default=None, help="where session engines run: this process "
                   "(default) or Ray actors on a cluster (docs/ray.md)")
    p.add_argument("--ray-address", default=None, help="with --engine ray: auto, or HOST:PORT of the head (default "
                   "OMGS_RAY_ADDRESS, else a one-node Ray instance of its own)")
    p.add_argument("--log-level", default="info")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from pydantic import ValidationError

    from omgs_engine.allocator import tune_allocator
    from omgs_engine.config import load_config, validation_problems

    from .app import StartupError, create_app, resolve_keys
    from .settings import ServerSettings

    overrides = {k: v for k, v in {"host": args.host, "port": args.port, "device": args.device,
                                   "data_dir": args.data_dir, "engine_config": args.engine_config,
                                   "engine": args.engine, "ray_address": args.ray_address}.items()
                 if v is not None}
    try:
        settings = ServerSettings(**overrides)
    except ValidationError as exc:
        print(f"omgs-server: invalid setting ({validation_problems(exc)}); see the OMGS_* table in "
              "docs/operations.md", file=sys.stderr)
        return 2
    problem = port_problem(settings.host, settings.port) if settings.port else None  # port 0: any free one
    if problem is not None:
        print(f"omgs-server: {problem}", file=sys.stderr)
        return 2
    if settings.engine_config is not None:  # the base every session starts from: checked before binding
        try:
            load_config(settings.engine_config)
        except (FileNotFoundError, ValueError) as exc:
            print(f"omgs-server: engine config {settings.engine_config}: {validation_problems(exc) or exc}",
                  file=sys.stderr)
            return 2
    tune_allocator()
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        resolve_keys(settings)  # refuse early (before binding) when auth would be off on a public address
    except StartupError as exc:
        print(f"omgs-server: {exc}", file=sys.stderr)
        return 2
    if settings.engine == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            print('omgs-server: --engine ray needs Ray: pip install "omgs[ray]"', file=sys.stderr)
            return 2
    if settings.device == "cuda" and settings.engine == "local":  # with ray, the GPUs are the workers'
        import torch

        if not torch.cuda.is_available():
            print("omgs-server: --device cuda, but torch sees no CUDA device (use --device cpu)", file=sys.stderr)
            return 2
    import uvicorn

    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level=args.log_level,
                ws="websockets-sansio", ws_max_size=settings.hard_message_bytes, ws_per_message_deflate=False,
                timeout_graceful_shutdown=10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
