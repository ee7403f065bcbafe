"""``omgs weights``: list the model weights omgs can use (:mod:`omgs_engine.weights`), or fetch one."""

from __future__ import annotations

import argparse
import json
import sys


def add_parser(sub) -> None:
    p = sub.add_parser("weights", help="list model weights omgs can use, or fetch one (needs internet)")
    wsub = p.add_subparsers(dest="weights_command")
    p.add_argument("--weights-dir", default=None, help="weights folder (default: config weights_dir / OMGS_WEIGHTS_DIR)")
    p.add_argument("--json", action="store_true")
    pf = wsub.add_parser("fetch", help="download one model from its official location, sha256-checked, resumable")
    pf.add_argument("name")
    pf.add_argument("--url", default=None, help="override the download URL (mirrors)")
    pf.add_argument("--sha256", default=None, help="override the expected sha256")
    pf.add_argument("--no-verify", action="store_true",
                    help="for files with no public hash: download unchecked and print the sha256")
    pf.add_argument("--weights-dir", dest="weights_dir_fetch", default=None)
    p.set_defaults(_handler=cmd_weights)


def cmd_weights(args: argparse.Namespace) -> int:
    """``omgs weights`` (list) and ``omgs weights fetch NAME``."""
    from ..weights import FetchError, fetch_model, resolve_weights_dir, status

    weights_dir = resolve_weights_dir(getattr(args, "weights_dir_fetch", None) or args.weights_dir)
    if getattr(args, "weights_command", None) == "fetch":
        try:
            fetch_model(args.name, weights_dir, url=args.url, sha256=args.sha256,
                        no_verify=getattr(args, "no_verify", False))
        except FetchError as exc:
            print(f"omgs weights fetch: error: {exc}", file=sys.stderr)
            return 1
        return 0
    rows = status(weights_dir)
    if args.json:
        sys.stdout.write(json.dumps({"weights_dir": str(weights_dir), "models": rows}) + "\n")
        return 0
    print(f"weights folder: {weights_dir}")
    header = f"{'name':<20} {'role':<32} {'present':<8} {'licence':<34} path"
    print(header)
    print("-" * len(header))
    for r in rows:
        lic = r["licence"] + ("" if r["commercial_use"] else " (non-commercial)")
        print(f"{r['name']:<20} {r['role']:<32} {'yes' if r['present'] else 'no':<8} {lic:<34} {r['path']}")
    print("\nfetch one with: omgs weights fetch NAME   (see `omgs weights --json` for files, URLs and config keys)")
    return 0
