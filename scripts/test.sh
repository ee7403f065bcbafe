#!/usr/bin/env bash
# Install omgs with the server and dev extras into .venv, then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh server,dev,ray
bash scripts/ensure_chromium.sh  # the viewer tests run in a real headless browser
exec .venv/bin/python -m pytest "$@"
