"""The generated pages match what their generators give now: docs/configuration.md from the config models,
BENCHMARKS.md and the README's status table from the committed benchmark JSON. Cheap: nothing is run or measured."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_omgs_{name}", REPO / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is made
    spec.loader.exec_module(mod)
    return mod


def test_configuration_page_is_current():
    gen = _load("gen_docs")
    page = (REPO / "docs" / "configuration.md").read_text()
    assert page == gen.render_config_page(), "docs/configuration.md is stale: run python scripts/gen_docs.py"


def test_configuration_page_lists_every_key():
    from omgs_engine.config import OmgsConfig

    def leaves(d: dict, prefix: str = ""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from leaves(v, f"{prefix}{k}.")
            else:
                yield prefix + k

    page = (REPO / "docs" / "configuration.md").read_text()
    missing = [k for k in leaves(OmgsConfig().model_dump()) if f"| `{k}` |" not in page]
    assert not missing, f"keys of `omgs config` missing from docs/configuration.md: {missing}"


def test_benchmarks_page_and_readme_status_are_current():
    bench = _load("benchmarks")
    page, readme = bench.render_all(write=False)
    assert (REPO / "BENCHMARKS.md").read_text() == page, \
        "BENCHMARKS.md is stale: run python scripts/benchmarks.py --render-only"
    assert (REPO / "README.md").read_text() == readme, \
        "README.md's status table is stale: run python scripts/benchmarks.py --render-only"


def test_benchmark_results_carry_their_provenance():
    """A result of a ``Bench`` record matches its record; every other JSON kept beside them (a script's own output:
    ladders, fault matrices, latency runs) says at least when, on which commit and machine, and by which command."""
    bench = _load("benchmarks")
    names = {b.name for b in bench.BENCHES}
    files = sorted((REPO / "benchmarks" / "results").glob("*.json"))
    assert files, "no benchmark results committed"
    for p in files:
        rec = json.loads(p.read_text())
        if p.stem not in names:
            prov = rec.get("provenance", rec)
            for key in ("date", "commit", "machine", "command"):
                assert prov.get(key), (p, key)
            assert len(prov["commit"]) == 40, p
            continue
        assert rec["name"] == p.stem, p
        assert len(rec["commit"]) == 40 and isinstance(rec["dirty"], bool), p
        for key in ("cpu", "cores", "ram_gib", "python", "torch"):
            assert key in rec["machine"], (p, key)
        assert rec["date"] and rec["command"] == next(b.command for b in bench.BENCHES if b.name == rec["name"]), p


def test_a_missing_result_renders_as_not_run():
    bench = _load("benchmarks")
    page = bench.render_page({})
    for b in bench.BENCHES:
        assert f"`{b.command}`" in page
    assert page.count("**never run**") == sum(b.needs == "cuda" for b in bench.BENCHES)


def test_one_record_adds_a_benchmark(monkeypatch):
    """A new benchmark is one Bench record: its table, rows and status line render from its JSON alone."""
    bench = _load("benchmarks")
    rec = bench.Bench("toy", "a new table", "toy run", "python -c 'print(1)'",
                      (bench.Col("n", "n"), bench.Col("ms", "t", ".1f")), output="lines",
                      headlines=(bench.Headline("toy time", "t", ".2f", unit=" ms", where={"n": 2}),))
    monkeypatch.setattr(bench, "BENCHES", [*bench.BENCHES, rec])
    result = {"name": "toy", "date": "2026-12-19T00:00:00+00:00", "commit": "0" * 40, "dirty": False,
              "machine": {"cpu": "x", "cores": 2, "ram_gib": 1.0, "python": "3", "torch": None,
                          "load_average": [0.5, 0, 0]},
              "command": rec.command, "wall_seconds": 1.0, "result": [{"n": 1, "t": 3.0}, {"n": 2, "t": 4.25}]}
    page = bench.render_page({"toy": result})
    assert "## a new table" in page
    assert "| toy run | 1 | 3.0 |" in page and "| toy run | 2 | 4.2 |" in page
    assert "| toy time | 4.25 ms | - | 2026-12-19, `0000000`, load 0.5 |" in bench.render_status({"toy": result})
