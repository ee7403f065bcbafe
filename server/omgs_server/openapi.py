"""Write (or check) ``openapi/openapi.json`` from the app: ``python -m omgs_server.openapi [--check] [PATH]``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_PATH = Path(__file__).resolve().parents[2] / "openapi" / "openapi.json"


def document() -> str:
    """The OpenAPI document of the app, as stable JSON text (sorted keys, trailing newline)."""
    from .app import create_app
    from .settings import ServerSettings

    app = create_app(ServerSettings(api_keys="unused"))  # the app is not started: nothing touches the disk
    return json.dumps(app.openapi(), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m omgs_server.openapi", description=__doc__.split("\n")[0])
    p.add_argument("path", nargs="?", default=str(DEFAULT_PATH))
    p.add_argument("--check", action="store_true", help="exit 1 when the file differs from the app")
    args = p.parse_args(argv)
    path, text = Path(args.path), document()
    if args.check:
        if not path.is_file() or path.read_text() != text:
            print(f"{path} is out of date: run python -m omgs_server.openapi", file=sys.stderr)
            return 1
        return 0
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
