"""Random tokens (session ids, API keys) that are safe to paste on a command line."""

from __future__ import annotations

import secrets


def new_token(nbytes: int) -> str:
    """``secrets.token_urlsafe(nbytes)`` that does not start with ``-``: one in 64 does, and a command line then reads
    it as an option (``omgs-client status -Xy...`` or ``--resume -Xy...`` fail in argparse)."""
    while True:
        token = secrets.token_urlsafe(nbytes)
        if not token.startswith("-"):
            return token
