"""Write the GPU image's engine config: ``configs/gpu.yaml`` plus each paper model found in the weights folder.

``python scripts/gpu_engine_config.py --out /tmp/omgs-engine.yaml`` (the GPU image runs this before omgs-server and
points OMGS_ENGINE_CONFIG at the result). For each role the first model of its list whose files are all present in the
weights folder (``omgs weights``) is switched on with the registry's own config keys; a role with none keeps the CPU
stand-in of configs/gpu.yaml, and the file's header and the printed report name it as a stand-in.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
#: role -> (models in order of preference, the stand-in when none is mounted)
ROLES = {
    "geometry": (["mast3r"], "classical frontend (CPU monocular stand-in for MASt3R)"),
    "masks": (["sam-vit-huge", "sam-vit-base"], "graph segmenter (CPU stand-in for SAM)"),
    "image-text": (["clip-vit-b16", "siglip-b16"], "none (text queries unavailable: no CLIP / SigLIP mounted)"),
}


def build(base: Path, weights_dir: Path) -> tuple[dict, dict]:
    """(config dict, report: role -> what it uses) for the weights present in ``weights_dir``."""
    from omgs_engine.config import OmgsConfig, _deep_merge, parse_override
    from omgs_engine.weights import status

    cfg = yaml.safe_load(base.read_text()) or {}
    rows = {r["name"]: r for r in status(weights_dir)}
    report = {}
    for role, (names, stand_in) in ROLES.items():
        found = next((n for n in names if n in rows and rows[n]["present"]), None)
        if found is None:
            report[role] = {"model": None, "stand_in": stand_in,
                            "missing": {n: rows[n]["missing"] for n in names if n in rows}}
            continue
        for item in rows[found]["config"].split():
            _deep_merge(cfg, parse_override(item))
        report[role] = {"model": found, "path": rows[found]["path"]}
    cfg["weights_dir"] = str(weights_dir)
    OmgsConfig.model_validate(cfg)  # refuse to write a config the engine would refuse
    return cfg, report


def main(argv: list[str] | None = None) -> int:
    from omgs_engine.weights import resolve_weights_dir

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", default=str(ROOT / "configs" / "gpu.yaml"))
    ap.add_argument("--weights-dir", default=None, help="default: OMGS_WEIGHTS_DIR, else ~/.cache/omgs/weights")
    ap.add_argument("--out", required=True)
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    args = ap.parse_args(argv)
    weights_dir = resolve_weights_dir(args.weights_dir)
    cfg, report = build(Path(args.base), weights_dir)
    head = [f"# written by scripts/gpu_engine_config.py from {args.base}, weights folder {weights_dir}"]
    for role, r in report.items():
        head.append(f"# {role}: " + (f"{r['model']} ({r['path']})" if r["model"] else f"STAND-IN: {r['stand_in']}"))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(head) + "\n" + yaml.safe_dump(cfg, sort_keys=False))
    if args.json:
        print(json.dumps(report))
    else:
        print("\n".join(h.removeprefix("# ") for h in head), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
