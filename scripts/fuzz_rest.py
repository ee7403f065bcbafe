"""Fuzz the whole REST surface of omgs-server from its OpenAPI file (Schemathesis on Hypothesis), against a real
CPU-mode server process.

    python scripts/fuzz_rest.py --examples 60            # starts its own server; writes benchmarks/results/fuzz_rest.json
    python scripts/fuzz_rest.py --url http://127.0.0.1:8000 --key KEY --examples 20 --out /tmp/fuzz.json

Every operation of ``openapi/openapi.json`` gets ``--examples`` generated cases in each of Schemathesis' two modes
(positive: data the schema allows; negative: data it forbids), with the session id drawn both from a real session (a
few frames streamed into it, so render / query / export reach the engine) and at random. Each answer must pass
Schemathesis' checks: not a 5xx, status code and content type declared, body matching the declared schema, auth
enforced (``ignored_auth`` re-sends a 2xx request without and with a wrong key). On top of that every operation is
sent once without a key and once with a wrong key, and must answer 401 ``unauthorized``.

Generation is seeded (``--seed``), so a run is reproducible; the test suite runs the same code with a small budget
(tests/server/test_fuzz_rest.py). ``fuzz()`` is the library both use.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import httpx
from script_support import synthetic_jpegs

ROOT = Path(__file__).resolve().parents[1]
OPENAPI = ROOT / "openapi" / "openapi.json"
#: an engine config every session of the fuzzed server starts from: CPU mapping kept cheap (few iterations, a
#: coarse pixel stride) so that sessions the fuzzer creates and finalizes cost little
CHEAP_ENGINE_YAML = """\
mapping:
  iterations_per_keyframe: 2
  final_iterations: 2
  pixel_stride: 4
semantics:
  sample_pixels: 256
"""
W, H = 160, 120


def _excluded_checks():
    from schemathesis.specs.openapi.checks import positive_data_acceptance

    # A schema-valid body may still be refused with 422 for rules OpenAPI cannot state: T_wc a rigid transform
    # (invalid_pose), exactly one of text / point, engine config keys (invalid_config: the overrides are free-form
    # in the schema, checked by the engine's config models). _check_error_body checks those answers instead.
    return [positive_data_acceptance]


EXCLUDED_CHECKS = _excluded_checks()
# operations whose answer is an endless stream, which a schema check cannot read to its end: left out of the generated
# cases (their auth is still probed by check_auth_refused; their behaviour is tested in tests/server/test_events.py)
STREAMING = frozenset({"GET /v1/sessions/{session_id}/events"})


def _check_error_body(resp) -> None:
    """Every 4xx / 5xx answer has the one error shape, with a code the contract lists."""
    from omgs_client.protocol import ERROR_CODES

    if resp.status_code < 400:
        return
    try:
        code = resp.json()["detail"]["code"]
    except Exception as exc:  # noqa: BLE001
        raise AssertionError(f"{resp.status_code} answer without the error shape: {resp.text[:300]}") from exc
    if code not in ERROR_CODES:
        raise AssertionError(f"{resp.status_code} answer with an unlisted code {code!r}: {resp.text[:300]}")


class FuzzFailure(AssertionError):
    """One or more cases failed a check; ``failures`` lists them (operation, mode, message)."""

    def __init__(self, failures: list[dict]):
        self.failures = failures
        lines = [f"{f['operation']} [{f['mode']}]: {f['message'][:1500]}" for f in failures]
        super().__init__(f"{len(failures)} fuzz failure(s):\n" + "\n\n".join(lines))


def make_session(url: str, key: str, frames: int = 6) -> str:
    """A session with ``frames`` synthetic frames streamed into it (so the map is not empty)."""
    import msgpack
    from websockets.sync.client import connect

    seq_frames, K = synthetic_jpegs(max(1, frames), W, H)
    h = {"Authorization": f"Bearer {key}"}
    r = httpx.post(url + "/v1/sessions", json={"name": "fuzz", "intrinsics": K}, headers=h, timeout=120)
    r.raise_for_status()
    sid = r.json()["session_id"]
    if frames == 0:
        return sid
    ws_url = url.replace("http", "ws", 1) + f"/v1/sessions/{sid}/stream"
    with connect(ws_url, additional_headers=h, max_size=None, open_timeout=30) as ws:
        msgpack.unpackb(ws.recv(timeout=30))
        for seq, (ts, img) in enumerate(seq_frames):
            ws.send(msgpack.packb({"type": "frame", "seq": seq, "timestamp": ts, "image": img}, use_bin_type=True))
            msgpack.unpackb(ws.recv(timeout=120))
        ws.send(msgpack.packb({"type": "end"}))
        while msgpack.unpackb(ws.recv(timeout=120))["type"] != "done":
            pass
    return sid


def _bare_request(url: str, method: str, path: str, headers: dict) -> httpx.Response:
    body = {} if method in ("POST", "PUT", "PATCH") else None
    return httpx.request(method, url + path, headers=headers, json=body, timeout=60)


def check_auth_refused(url: str, schema_doc: dict, sid: str) -> list[dict]:
    """Every operation that declares the Bearer scheme, without a key and with a wrong key: 401 ``unauthorized``."""
    failures = []
    for path, ops in schema_doc["paths"].items():
        for method, op in ops.items():
            if not op.get("security"):
                continue
            real = path.replace("{session_id}", sid)
            for label, headers in (("no key", {}), ("wrong key", {"Authorization": "Bearer not-a-key"}),
                                   ("not bearer", {"Authorization": "Basic dXNlcjpwYXNz"})):
                r = _bare_request(url, method.upper(), real, headers)
                code = None
                try:
                    code = r.json()["detail"]["code"]
                except Exception:
                    pass
                if r.status_code != 401 or code != "unauthorized":
                    failures.append({"operation": f"{method.upper()} {path}", "mode": label,
                                     "message": f"expected 401 unauthorized, got {r.status_code}: {r.text[:300]}"})
    return failures


def fuzz(url: str, key: str, sid: str, *, examples: int, seed: int = 0, modes=("positive", "negative"),
         request_timeout: float = 120.0, log=print) -> dict:
    """Run the fuzz; returns ``{"cases": n, "per_operation": {...}, "statuses": {...}, "failures": [...]}``.

    ``sid`` is a live session of ``key`` (drawn for ``{session_id}`` half the time); it is never deleted: the
    DELETE operation gets a fresh session made for it when its draw names the real one."""
    import hypothesis
    import hypothesis.errors
    import hypothesis.strategies as st
    import schemathesis
    from schemathesis import GenerationMode

    schema_doc = json.loads(OPENAPI.read_text())
    schema = schemathesis.openapi.from_path(OPENAPI)
    auth = {"Authorization": f"Bearer {key}"}
    result: dict = {"cases": 0, "per_operation": {}, "statuses": {}, "failures": [], "auth_probes": 0}
    made: list[str] = []  # sessions the fuzzer created (POST /v1/sessions answered 201): deleted after each case

    for item in schema.get_all_operations():
        op = item.ok()
        label = f"{op.method.upper()} {op.path}"
        if label in STREAMING:  # an endless text/event-stream: tests/server/test_events.py checks it; auth below
            continue
        has_sid = "{session_id}" in op.path
        for mode in modes:
            gen = GenerationMode.POSITIVE if mode == "positive" else GenerationMode.NEGATIVE
            strategy = op.as_strategy(generation_mode=gen)
            victim = {"sid": None} if op.method.upper() == "DELETE" else None
            if has_sid:
                target = "victim" if victim is not None else sid
                real = op.as_strategy(generation_mode=gen, path_parameters={"session_id": target})
                strategy = st.one_of(real, strategy)
            count = {"n": 0}
            run = _case_runner(op, label, mode, strategy, count, victim, url, key, auth, examples, seed,
                               request_timeout, result, made, log)
            t0 = time.monotonic()
            try:
                run()
            except hypothesis.errors.Unsatisfiable:  # nothing to vary (e.g. no parameter to make invalid)
                pass
            except BaseException as exc:  # noqa: BLE001 - the (shrunk) failure (an exception group), reported
                if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                    raise
                result["failures"].append({"operation": label, "mode": mode, "message": f"{type(exc).__name__}: "
                                                                                       f"{exc}"})
            result["per_operation"][f"{label} [{mode}]"] = count["n"]
            result["cases"] += count["n"]
            log(f"{label:45s} {mode:8s} {count['n']:4d} cases {time.monotonic() - t0:6.1f}s")
    auth_failures = check_auth_refused(url, schema_doc, sid)
    result["auth_probes"] = 3 * sum(1 for ops in schema_doc["paths"].values() for o in ops.values()
                                    if o.get("security"))
    result["failures"] += auth_failures
    return result


def _case_runner(op, label, mode, strategy, count, victim, url, key, auth, examples, seed, request_timeout, result,
                 made, log):
    """The Hypothesis test of one operation and mode (a closure: @given takes no defaulted arguments)."""
    import hypothesis
    from hypothesis import HealthCheck, Phase, given, settings

    @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck),
              phases=[Phase.explicit, Phase.generate, Phase.shrink], print_blob=True)
    @hypothesis.seed(seed)
    @given(case=strategy)
    def run(case):
        headers = dict(case.headers or {})
        headers.update(auth)
        case.headers = headers
        if victim is not None and case.path_parameters.get("session_id") == "victim":
            victim["sid"] = victim["sid"] or make_session(url, key, frames=0)
            case.path_parameters["session_id"] = victim["sid"]
        t0 = time.monotonic()
        resp = case.call(base_url=url, timeout=request_timeout)
        took = time.monotonic() - t0
        count["n"] += 1
        status = resp.status_code
        result["statuses"][str(status)] = result["statuses"].get(str(status), 0) + 1
        if op.method.upper() == "POST" and op.path == "/v1/sessions" and status == 201:
            made.append(resp.json()["session_id"])
        if victim is not None and case.path_parameters.get("session_id") == victim["sid"] and status == 204:
            victim["sid"] = None
        try:
            case.validate_response(resp, headers=headers, excluded_checks=EXCLUDED_CHECKS,
                                   transport_kwargs={"base_url": url, "timeout": request_timeout})
            _check_error_body(resp)
        finally:
            for s in made:
                httpx.delete(f"{url}/v1/sessions/{s}", headers=auth, timeout=120)
            made.clear()
        if took > 30:
            log(f"  slow: {label} [{mode}] {status} in {took:.1f}s")

    return run


def start_server(tmp: Path, key: str, extra_env: dict | None = None):
    """A real omgs-server (CPU) on a free port, engine config kept cheap. Returns the ``ServerProcess``."""
    sys.path.insert(0, str(ROOT))
    from tests.server.live_server import ServerProcess

    cfg = tmp / "engine.yaml"
    cfg.write_text(CHEAP_ENGINE_YAML)
    env = {"OMGS_ENGINE_CONFIG": str(cfg), "OMGS_FSYNC": "false", "OMGS_MAX_SESSIONS": "16", **(extra_env or {})}
    return ServerProcess(tmp / "data", key, env=env).start()


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except Exception:
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--url", help="a running server (default: start one)")
    p.add_argument("--key", help="API key for --url")
    p.add_argument("--examples", type=int, default=60, help="cases per operation and mode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fuzz_rest.json"))
    p.add_argument("--notes", default="")
    args = p.parse_args(argv)
    t0 = time.monotonic()
    srv = None
    tmpdir = tempfile.TemporaryDirectory(prefix="omgs-fuzz-")
    url, key = args.url, args.key
    if url is None:
        key = "fuzz-key"
        srv = start_server(Path(tmpdir.name), key)
        url = srv.url
    try:
        sid = make_session(url, key)
        res = fuzz(url, key, sid, examples=args.examples, seed=args.seed)
        if srv is not None:
            res["server_alive"] = srv.proc is not None and srv.proc.poll() is None
            log_text = srv.log()
            res["server_tracebacks"] = log_text.count("Traceback")
    finally:
        if srv is not None:
            srv.stop()
        tmpdir.cleanup()
    out = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": _commit(),
           "machine": f"{platform.node()} {platform.machine()} {platform.processor() or ''}".strip(),
           "python": platform.python_version(),
           "command": "python " + " ".join([str(Path(sys.argv[0]).relative_to(ROOT)
                                                 if Path(sys.argv[0]).is_absolute() else sys.argv[0])]
                                                + (argv if argv is not None else sys.argv[1:])),
           "seconds": round(time.monotonic() - t0, 1), "examples_per_operation_and_mode": args.examples,
           "seed": args.seed, "notes": args.notes, **res}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"\n{res['cases']} cases + {res['auth_probes']} auth probes, {len(res['failures'])} failure(s) "
          f"in {out['seconds']} s -> {args.out}")
    for f in res["failures"]:
        print(f"- {f['operation']} [{f['mode']}]: {f['message'][:2000]}\n")
    return 1 if res["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
