#!/usr/bin/env bash
# Install omgs with the server extra into .venv, then run the demo on the embedded default (CPU backends, a synthetic
# scene the project makes itself). Outputs go to demo_out/ (or the folder given as the first argument).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh server
exec .venv/bin/python -m omgs_client.demo "${1:-demo_out}"
