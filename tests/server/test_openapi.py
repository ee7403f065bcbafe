"""openapi/openapi.json must match the app (regenerate with ``python -m omgs_server.openapi``)."""

from __future__ import annotations

import json

from omgs_server.openapi import DEFAULT_PATH, document


def test_openapi_file_is_up_to_date():
    assert DEFAULT_PATH.is_file(), "openapi/openapi.json missing: run python -m omgs_server.openapi"
    assert DEFAULT_PATH.read_text() == document(), "openapi/openapi.json is out of date: run " \
                                                   "python -m omgs_server.openapi"


def test_openapi_covers_the_contract():
    doc = json.loads(document())
    paths = doc["paths"]
    for p in ("/v1/sessions", "/v1/sessions/{session_id}", "/v1/sessions/{session_id}/render",
              "/v1/sessions/{session_id}/query", "/v1/sessions/{session_id}/map",
              "/v1/sessions/{session_id}/trajectory", "/v1/sessions/{session_id}/finalize", "/healthz", "/metrics"):
        assert p in paths, p
    assert "HTTPBearer" in doc["components"]["securitySchemes"]
    assert "ErrorResponse" in doc["components"]["schemas"]


def test_every_error_code_the_server_raises_is_in_the_contract():
    """The codes in ``raise ApiError(status, "code", ...)`` / ``FrameError("code", ...)`` / ``ImageError("code", ...)``
    across the server's source are all listed (with their meaning) in ``omgs_client.protocol.ERROR_CODES``."""
    import re
    from pathlib import Path

    import omgs_server
    from omgs_client.protocol import ERROR_CODES

    used: set[str] = set()
    for path in Path(omgs_server.__file__).parent.glob("*.py"):
        src = path.read_text()
        used |= set(re.findall(r'(?:FrameError|ImageError)\(\s*"([a-z_]+)"', src))
        used |= set(re.findall(r'ApiError\(\s*\d+,\s*"([a-z_]+)"', src))
    assert {"intrinsics_mismatch", "corrupt_image", "session_not_found"} <= used  # the scan finds them
    assert used <= set(ERROR_CODES), sorted(used - set(ERROR_CODES))
