"""``omgs config``: print the default configuration (or a loaded one) as YAML."""

from __future__ import annotations

import argparse
import sys

from ._common import add_config_args


def add_parser(sub) -> None:
    p = sub.add_parser("config", help="print the default configuration (or a loaded one) as YAML")
    add_config_args(p)
    p.set_defaults(_handler=cmd_config)


def cmd_config(args: argparse.Namespace) -> int:
    import yaml

    from ..config import load_config

    cfg = load_config(args.config, args.overrides)
    sys.stdout.write(yaml.safe_dump(cfg.model_dump(), sort_keys=False))
    return 0
