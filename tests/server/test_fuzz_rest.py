"""The whole REST surface fuzzed from openapi/openapi.json (Schemathesis) against a real CPU-mode omgs-server, with a
small seeded budget; scripts/fuzz_rest.py runs the same with a larger one and records it."""

from __future__ import annotations

from pathlib import Path

import pytest

from .conftest import load_script

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = 15  # per operation and mode: ~300 cases, ~45 s on 2 shared cores


@pytest.fixture(scope="module")
def fz():
    return load_script("fuzz_rest")


@pytest.fixture(scope="module")
def server(tmp_path_factory, fz):
    srv = fz.start_server(tmp_path_factory.mktemp("fuzz-rest"), "fuzz-key", {"OMGS_KEY_MAX_SESSIONS": "4"})
    yield srv
    srv.stop()


def test_rest_fuzz_no_5xx_schema_conformant_auth_enforced(server, fz, capsys):
    sid = fz.make_session(server.url, server.key, frames=4)
    res = fz.fuzz(server.url, server.key, sid, examples=EXAMPLES, seed=0, log=lambda *_: None)
    with capsys.disabled():
        print(f"\nREST fuzz: {res['cases']} cases + {res['auth_probes']} auth probes, statuses {res['statuses']}")
    assert not res["failures"], fz.FuzzFailure(res["failures"])
    assert res["cases"] >= 10 * EXAMPLES  # the budget really ran (every operation but /healthz has inputs)
    assert server.proc.poll() is None and "Traceback" not in server.log()
    # the real session survived the fuzz (never deleted, still answering)
    import httpx

    assert httpx.get(f"{server.url}/v1/sessions/{sid}", headers=server.headers).status_code == 200


def test_malformed_json_body_is_422_not_400(server):
    import httpx

    r = httpx.post(server.url + "/v1/sessions", content=b"{not json", headers={**server.headers,
                                                                             "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"]["code"] == "invalid_request"


def test_text_routes_document_json_errors():
    import json

    doc = json.loads((ROOT / "openapi" / "openapi.json").read_text())
    for path in ("/v1/sessions/{session_id}/trajectory", "/metrics"):
        responses = doc["paths"][path]["get"]["responses"]
        assert list(responses["200"]["content"]) == ["text/plain"]
        assert list(responses["401"]["content"]) == ["application/json"]  # was text/plain: the body is JSON
