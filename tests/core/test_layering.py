"""The engine's imports point one way: core < datasets, tracking, mapping, semantics < system < export, eval, bench < cli.

Every module of ``omgs_engine`` is parsed (not imported) and each of its imports, the ones inside functions included,
is checked against the layer of the module that makes it. A module may import its own package and anything in a lower
layer; the four packages of the middle layer may not import each other (they meet in ``system``); the packages of the
export / eval / bench layer may use each other. A new top-level module or package must be given a layer here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ENGINE = Path(__file__).resolve().parents[2] / "omgs_engine"

CORE, PARTS, SYSTEM, TOOLS, CLI = range(5)
LAYER_NAMES = {CORE: "core", PARTS: "datasets/tracking/mapping/semantics", SYSTEM: "system",
               TOOLS: "export/eval/bench", CLI: "cli"}
# top-level module or package of omgs_engine -> layer
LAYERS = {
    # core: imports nothing of the engine outside the core
    "config": CORE, "choices": CORE, "camera": CORE, "lie": CORE, "keyframe": CORE, "io": CORE, "frame": CORE,
    "threads": CORE, "allocator": CORE, "state_io": CORE, "weights": CORE,
    "datasets": PARTS, "tracking": PARTS, "mapping": PARTS, "semantics": PARTS,
    "system": SYSTEM,  # system.py today, the system/ package once it is split
    "export": TOOLS, "eval": TOOLS, "bench": TOOLS,
    "cli": CLI,  # cli.py today, the cli/ package once the commands move there
    "run": TOOLS,  # `omgs run`'s library function (run_offline); its command is cli/run.py
    "entry": CLI,  # the console-script shim that names the missing extra
}
# layers whose packages may import each other
SIBLINGS_ALLOWED = {CORE, TOOLS}

# Imports that point the wrong way today, each with the reason it stays for now, as (top-level module that imports,
# top-level module imported), so that an entry survives a package split. An entry that no longer occurs fails the
# test, so the list only shrinks.
ALLOWED: set[tuple[str, str]] = {
    # SlamSystem.export_ply calls export.ply.write_ply (system.py:598): to go when the PLY writer moves below system
    # or the export moves out of SlamSystem (system.py is being split into system/ separately)
    ("omgs_engine.system", "omgs_engine.export"),
    # `python -m omgs_engine.bench.mapping` (the documented bench command) runs cli.bench_mapping.main from the
    # module's __main__ block: to go when the docs and scripts call `omgs bench mapping`
    ("omgs_engine.bench", "omgs_engine.cli"),
}


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every engine import in ``path`` (relative ones resolved, lazy ones included);
    ``from package import name`` counts as an import of ``package.name``."""
    name = _module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out += [(node.lineno, f"{mod}.{a.name}") for a in node.names]
    return [(line, m) for line, m in out if m.split(".")[0] == root.name]


def layering_violations(root: Path, layers: dict[str, int], allowed: set[tuple[str, str]] = frozenset()
                        ) -> tuple[list[str], set[tuple[str, str]]]:
    """-> (one line per import pointing the wrong way or touching an unclassified module, the allow-list entries
    that were used)."""
    problems, used = [], set()
    for path in sorted(root.rglob("*.py")):
        src = _module_name(path, root)
        src_top = src.split(".")[1] if "." in src else None
        if src_top is None:
            continue  # the package's own __init__
        if src_top not in layers:
            problems.append(f"{path.relative_to(root.parent)}: top-level module {src_top!r} has no layer")
            continue
        for line, target in _imports(path, root):
            parts = target.split(".")
            if len(parts) < 3 and parts[-1] not in layers:
                continue  # `from omgs_engine import __version__` and the like
            dst_top = parts[1]
            if dst_top == src_top:
                continue
            if dst_top not in layers:
                problems.append(f"{path.relative_to(root.parent)}:{line}: imports {target}, whose top-level module "
                                f"{dst_top!r} has no layer")
                continue
            a, b = layers[src_top], layers[dst_top]
            if b < a or (a == b and a in SIBLINGS_ALLOWED):
                continue
            key = (f"{root.name}.{src_top}", f"{root.name}.{dst_top}")
            if key in allowed:
                used.add(key)
                continue
            problems.append(f"{path.relative_to(root.parent)}:{line}: {src} ({LAYER_NAMES[a]}) imports {target} "
                            f"({LAYER_NAMES[b]})")
    return problems, used


def test_engine_imports_point_one_way():
    problems, used = layering_violations(ENGINE, LAYERS, ALLOWED)
    assert not problems, "imports against the layering:\n" + "\n".join(problems)
    assert used == ALLOWED, f"allow-list entries that no longer occur (remove them): {sorted(ALLOWED - used)}"


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "omgs_engine"
    for rel, text in {"__init__.py": "", **files}.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return root


MID = "(datasets/tracking/mapping/semantics)"


@pytest.mark.parametrize(("files", "expected"), [
    # a middle-layer package reaching up into eval, relative and absolute, at import time or inside a function
    ({"datasets/__init__.py": "", "datasets/tum.py": "from ..eval.trajectory import read_tum\n",
      "eval/__init__.py": "", "eval/trajectory.py": ""},
     [f"omgs_engine.datasets.tum {MID} imports omgs_engine.eval.trajectory.read_tum (export/eval/bench)"]),
    ({"mapping/__init__.py": "def f():\n    import omgs_engine.tracking.base\n", "tracking/__init__.py": ""},
     [f"omgs_engine.mapping {MID} imports omgs_engine.tracking.base {MID}"]),
    # the core importing a package above it; `from .. import x` resolves to the module x
    ({"lie.py": "from . import system\n", "system.py": ""}, ["omgs_engine.lie (core) imports omgs_engine.system (system)"]),
    # allowed: down the layers, inside one package, between the tools, core to core
    ({"bench/__init__.py": "from ..eval import ate\nfrom ..system import S\n", "eval/__init__.py": "",
      "system.py": "from .tracking import base\nfrom .camera import Intrinsics\n", "tracking/__init__.py": "",
      "tracking/base.py": "from ..keyframe import Keyframe\n", "keyframe.py": "",
      "camera.py": "from .lie import hat\n", "lie.py": ""}, []),
])
def test_checker_finds_what_points_the_wrong_way(tmp_path, files, expected):
    problems, _ = layering_violations(_tree(tmp_path, files), LAYERS)
    assert [p.split(": ", 1)[1] for p in problems] == expected


def test_checker_wants_every_top_level_module_placed(tmp_path):
    problems, _ = layering_violations(_tree(tmp_path, {"extras.py": "", "lie.py": "from .gadgets import x\n"}), LAYERS)
    assert len(problems) == 2 and "'extras' has no layer" in problems[0] and "'gadgets' has no layer" in problems[1]


def test_allow_list_entries_are_used_and_reported(tmp_path):
    root = _tree(tmp_path, {"datasets/__init__.py": "from ..eval import x\n", "eval/__init__.py": ""})
    assert layering_violations(root, LAYERS, {("omgs_engine.datasets", "omgs_engine.eval")}) == (
        [], {("omgs_engine.datasets", "omgs_engine.eval")})
